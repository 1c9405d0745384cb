"""Where the test suite's compile time goes: a pytest plugin and its summary.

Two thirds of the suite's test time is XLA compiling (docs/decisions.md, "Fewer
compiles in the suite"). The plugin logs every "Finished XLA compilation" message
jax emits in the test processes (not in the CLI subprocesses tests start), with the
test that triggered it, one file per process in COMPILE_CENSUS_DIR; the summary
counts compiles and seconds by program and, for one program, by test::

    COMPILE_CENSUS_DIR=/tmp/census PYTHONPATH=benchmarks \\
        python -m pytest -n 2 -p no:cacheprovider -p compile_census
    python benchmarks/compile_census.py /tmp/census [--program estimate_core]

Compile seconds read with two workers on two cores include the other worker's
load; the counts do not depend on the machine.
"""

from __future__ import annotations

import argparse
import logging
import os
from collections import defaultdict
from pathlib import Path

PREFIX = "Finished XLA compilation of "
_CURRENT = ["(no test)"]


class _Handler(logging.Handler):
    def __init__(self, out: Path):
        super().__init__(level=logging.DEBUG)
        self.path = out / f"{os.getpid()}.tsv"

    def emit(self, record: logging.LogRecord) -> None:
        try:
            msg = record.getMessage()
        except Exception:  # a malformed record is not the census's business
            return
        if msg.startswith(PREFIX):
            # "Finished XLA compilation of jit(name) in 1.23 sec"
            name, _, rest = msg[len(PREFIX):].partition(" in ")
            with open(self.path, "a") as f:
                f.write(f"{_CURRENT[0]}\t{name}\t{rest.split()[0]}\n")


def pytest_configure(config) -> None:
    out = os.environ.get("COMPILE_CENSUS_DIR")
    if not out:
        raise SystemExit("compile_census: set COMPILE_CENSUS_DIR to a folder for its logs")
    Path(out).mkdir(parents=True, exist_ok=True)
    logger = logging.getLogger("jax._src.dispatch")
    logger.setLevel(logging.DEBUG)
    logger.addHandler(_Handler(Path(out)))


def pytest_runtest_setup(item) -> None:
    _CURRENT[0] = item.nodeid


def summarize(folder: Path, program: str | None = None, top: int = 15) -> str:
    """The census of ``folder`` as text: compiles and seconds by program (the
    ``top`` largest), and by test for ``program`` (e.g. "estimate_core")."""
    rows = []
    for path in sorted(folder.glob("*.tsv")):
        for line in path.read_text().splitlines():
            test, name, sec = line.split("\t")
            rows.append((test, name, float(sec)))
    if not rows:
        raise SystemExit(f"{folder}: no census logs (*.tsv)")
    by_name = defaultdict(lambda: [0, 0.0])
    for _, name, sec in rows:
        by_name[name][0] += 1
        by_name[name][1] += sec
    total = sum(sec for _, _, sec in rows)
    lines = [f"{len(rows)} compiles, {total:.1f} s in all (test processes only)",
             f"{'seconds':>8} {'count':>6}  program"]
    for name, (n, sec) in sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]:
        lines.append(f"{sec:8.1f} {n:6d}  {name}")
    if program:
        per_test = defaultdict(lambda: [0, 0.0])
        for test, name, sec in rows:
            if name == f"jit({program})":
                per_test[test][0] += 1
                per_test[test][1] += sec
        lines += ["", f"jit({program}) by test:"]
        for test, (n, sec) in sorted(per_test.items()):
            lines.append(f"{sec:8.1f} {n:6d}  {test}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path, help="COMPILE_CENSUS_DIR of a census run")
    ap.add_argument("--program", help="also count this program's compiles by test, "
                                      "e.g. estimate_core")
    ap.add_argument("--top", type=int, default=15, help="programs listed (default 15)")
    args = ap.parse_args(argv)
    print(summarize(args.folder, args.program, args.top))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
