import sys

from endostate.cli import main

sys.exit(main())
