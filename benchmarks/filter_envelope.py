"""The endoscope UKF on worlds at the edges of DESIGN 6's "about" (issue 9: what real data does).

DESIGN 6 gives most of the synthetic world's levels as "about": LVDT noise about
0.01 mm, load-cell noise about 0.05 N, camera fixes at about 30 Hz with sd about
0.5 mm and 0.5 deg, about 20 % missing and 2 % gross outliers, a contact force
that wanders "a few per cent, seconds", a log at 1 kHz. A simulator written from
DESIGN alone, or a real scope, may sit anywhere near those levels, while the model
file states one value each. Each case below moves one level of
``endostate.sim.world.WorldConfig`` to a plausible other reading of DESIGN's words
(named in ENVELOPE); the filter keeps the shipped model file. The table is
benchmarks/filter_mismatch.py's (its ``print_study``): 2-sd coverage of force,
slack, tip x, tip y and tip angle, NEES/5 with its chi-square 95 % band, RMSE,
camera on and off, one full-length run per world.

    python benchmarks/filter_envelope.py [--seeds 100 ... 109] [--cases none lvdt_noise ...]
                                         [--stride 10] [--model FILE] [--json FILE]
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import endostate  # noqa: F401,E402  (float64)
from endostate.params import load_model  # noqa: E402
from endostate.sim.world import WorldConfig  # noqa: E402
from filter_mismatch import print_study, study_parser  # noqa: E402

#: name -> (WorldConfig fields, the reading of DESIGN 6 it stands for)
ENVELOPE = {
    "none": ({}, "the world as endostate.sim.world draws it"),
    "lvdt_noise": ({"lvdt_sd_mm": 0.015}, "LVDT noise 0.015 mm ('about 0.01 mm')"),
    "loadcell_noise": ({"loadcell_sd_n": 0.075}, "load-cell noise 0.075 N ('about 0.05 N')"),
    "camera_noise": ({"camera_pos_sd_mm": 0.75, "camera_angle_sd_deg": 0.75},
                     "camera sd 0.75 mm and 0.75 deg ('about 0.5 mm and 0.5 deg')"),
    "camera_sparse": ({"camera_rate_hz": 25.0, "camera_missing_prob": 0.3,
                       "camera_outlier_prob": 0.04},
                      "camera at 25 Hz, 30 % missing, 4 % gross outliers ('about 30 Hz', "
                      "'about 20 %', 'about 2 %')"),
    "wander_fast": ({"force_wander_frac": 0.05, "force_wander_tau_s": 1.0},
                    "force wander sd 5 %, time constant 1 s ('a few per cent, seconds')"),
    "wander_slow": ({"force_wander_frac": 0.05, "force_wander_tau_s": 5.0},
                    "force wander sd 5 %, time constant 5 s ('a few per cent, seconds')"),
    "rate_500hz": ({"sample_rate_hz": 500.0}, "a log at 500 Hz (DESIGN: 1 kHz)"),
    "rate_2khz": ({"sample_rate_hz": 2000.0}, "a log at 2 kHz (DESIGN: 1 kHz)"),
    "chatter_strong": ({"chatter_fundamental_n_per_n": (0.3, 0.3)},
                       "chatter fundamental 0.3 N per N in every run (the top of 0.1-0.3)"),
}


def cases(names, duration_scale: float = 1.0) -> list:
    """[(name, WorldConfig)] for ENVELOPE names; one line for an unknown name."""
    unknown = [n for n in names if n not in ENVELOPE]
    if unknown:
        raise SystemExit(f"filter_envelope: unknown case {unknown[0]!r}; expected one of "
                         f"{', '.join(ENVELOPE)}")
    return [(n, WorldConfig(duration_scale=duration_scale)._replace(**ENVELOPE[n][0]))
            for n in names]


def main(argv: list[str] | None = None) -> int:
    p = study_parser(__doc__.splitlines()[0])
    p.add_argument("--cases", nargs="+", default=list(ENVELOPE))
    args = p.parse_args(argv)
    print("$ python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])]))
    todo = cases(args.cases, args.duration_scale)
    model = load_model(args.model)
    for name, _ in todo:
        print(f"  {name}: {ENVELOPE[name][1]}")
    print_study(todo, args, model, first_column="case")
    return 0


if __name__ == "__main__":
    sys.exit(main())
