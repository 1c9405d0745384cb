"""Do two versions of endostate write the same report and coverage page?

Made for issue 10 item 4 (the pages moved from f-strings to templates): one
version writes the pages, the other writes them from the same inputs, and the
two are compared as parsed HTML (start tags, attributes and
whitespace-normalised text; image sources and the footer's time stamp aside),
as decoded PNG pixels, and byte for byte (summary.md, predictions.csv).

    git archive <old commit> src | tar -x -C /tmp/old
    PYTHONPATH=/tmp/old/src python benchmarks/compare_pages.py make /tmp/pages old
    PYTHONPATH=src python benchmarks/compare_pages.py make /tmp/pages new
    python benchmarks/compare_pages.py compare /tmp/pages old new

``make`` simulates and calibrates a small campaign (4 runs, 2 batches) the
first time and runs a tiny coverage study, keeping the arguments its page was
written from (WORK/covargs.pkl); later calls reuse both.
"""

from __future__ import annotations

import argparse
import base64
import filecmp
import inspect
import io
import pickle
import time
from html.parser import HTMLParser
from pathlib import Path

import numpy as np


def make(work: Path, label: str) -> None:
    from endostate.calibrate.fit import calibrate_campaign
    from endostate.report import build_report
    from endostate.sim.world import WorldConfig, simulate_campaign
    import endostate.validation.coverage as cov
    import endostate.validation.page as vp

    work.mkdir(parents=True, exist_ok=True)
    camp, post = work / "camp", work / "posterior.nc"
    if not (camp / "runs.csv").exists():
        simulate_campaign(camp, n_runs=4, n_batches=2, seed=11,
                          config=WorldConfig(duration_scale=0.2), progress=False)
    if not post.exists():
        calibrate_campaign(camp, out=post, chains=2, draws=100, warmup=100, progress=False)
    t = time.perf_counter()
    build_report(camp, posterior=post, out=work / label, detail_runs=1, progress=False)
    print(f"{label}: report in {time.perf_counter() - t:.1f} s")
    args_file = work / "covargs.pkl"
    if not args_file.exists():
        captured = {}
        real = vp.write_coverage_page

        def capture(*a, **k):
            captured["a"], captured["k"] = a, k
            return real(*a, **k)
        vp.write_coverage_page = capture
        cov.write_coverage_page = capture  # where the study looks it up, if imported there
        sbc = cov.SBCConfig(n_batches=2, runs_per_batch=3, heldout_per_batch=1, chains=1,
                            warmup=80, draws=80, rank_draws=19, chain_method="sequential")
        cov.run_coverage(reps=2, filter_reps=2, out=work / f"cov_{label}",
                         scheduler="synchronous", seed=3, sbc=sbc, progress=False,
                         filter_config=cov.FilterCheckConfig(duration_scale=0.1,
                                                             method="paper"))
        captured["k"] = {k: v for k, v in captured["k"].items()
                         if k not in ("levels", "filter_band")}
        args_file.write_bytes(pickle.dumps(captured))
    else:
        c = pickle.loads(args_file.read_bytes())
        extra = {}
        if "levels" in inspect.signature(vp.write_coverage_page).parameters:
            extra = {"levels": cov.LEVELS, "filter_band": cov.FILTER_2SD_BAND}
        vp.write_coverage_page(work / f"cov_{label}", *c["a"][1:], **c["k"], **extra)


class _Events(HTMLParser):
    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.events, self.imgs = [], []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a.pop("src"))
        self.events.append(("<", tag, tuple(sorted(a.items()))))

    def handle_endtag(self, tag):
        self.events.append((">", tag))

    def handle_data(self, data):
        text = " ".join(data.split())
        if not text or text.startswith("Made by"):
            return
        if self.events and self.events[-1][0] == "t":
            self.events[-1] = ("t", self.events[-1][1] + " " + text)
        else:
            self.events.append(("t", text))


def _pixels(src: str) -> np.ndarray:
    from PIL import Image

    raw = base64.b64decode(src.split(",", 1)[1])
    return np.asarray(Image.open(io.BytesIO(raw)).convert("RGB"))


def compare_page(a: Path, b: Path) -> bool:
    pa, pb = _Events(), _Events()
    pa.feed(a.read_text(encoding="utf-8"))
    pb.feed(b.read_text(encoding="utf-8"))
    same = pa.events == pb.events
    headings = [pa.events[i + 1][1] for i, e in enumerate(pa.events) if e == ("<", "h2", ())]
    print(f"{a.name}: {len(pa.events)} and {len(pb.events)} events, "
          f"{'equal' if same else 'DIFFERENT'}; headings {headings}")
    if not same:
        import difflib

        for line in list(difflib.unified_diff([repr(e) for e in pa.events],
                                              [repr(e) for e in pb.events], lineterm="",
                                              n=1))[:40]:
            print("  " + line)
    figs = len(pa.imgs) == len(pb.imgs) and all(
        np.array_equal(_pixels(x), _pixels(y)) for x, y in zip(pa.imgs, pb.imgs))
    print(f"{a.name}: {len(pa.imgs)} and {len(pb.imgs)} figures, "
          f"{'identical pixels' if figs else 'DIFFERENT'}")
    return same and figs


def compare(work: Path, old: str, new: str) -> bool:
    ok = compare_page(work / old / "report.html", work / new / "report.html")
    ok &= compare_page(work / f"cov_{old}" / "coverage.html", work / f"cov_{new}" / "coverage.html")
    for a, b in [(work / old / "summary.md", work / new / "summary.md"),
                 (work / old / "predictions.csv", work / new / "predictions.csv"),
                 (work / f"cov_{old}" / "summary.md", work / f"cov_{new}" / "summary.md")]:
        same = filecmp.cmp(a, b, shallow=False)
        print(f"{a.parent.name}/{a.name}: {'byte-identical' if same else 'DIFFERENT'}")
        ok &= same
    return ok


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make")
    m.add_argument("work", type=Path)
    m.add_argument("label")
    c = sub.add_parser("compare")
    c.add_argument("work", type=Path)
    c.add_argument("old")
    c.add_argument("new")
    args = p.parse_args()
    if args.cmd == "make":
        make(args.work, args.label)
        return 0
    return 0 if compare(args.work, args.old, args.new) else 1


if __name__ == "__main__":
    raise SystemExit(main())
