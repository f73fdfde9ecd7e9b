"""Two dynamics trainings of one scene, compared trajectory by trajectory: for each split
the horizon-mean Chamfer to the simulator's particles of A's model, B's model and A's
trivial predictors, A over B paired by trajectory (``intphys.metrics.paired``), and each
model over the better trivial predictor (issue 6's target).

    python scripts/compare_rollouts.py A.json B.json [--names A B]

A and B are metrics JSONs as ``train_dynamics`` writes them (``metrics/dynamics/<Scene>.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from intphys.metrics.paired import compare  # noqa: E402

TRIVIAL = ("static", "follow_shape")


def interval(c: dict | None) -> str:
    if c is None or c["ratio"] is None:
        return "n/a (no per-trajectory values)"
    return f"{c['ratio']:.3f} [{c['low']:.3f}, {c['high']:.3f}], {c['wins']} of {c['trajectories']} won"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--names", nargs=2, default=("A", "B"))
    args = ap.parse_args()
    a, b = (json.loads(Path(f).read_text()) for f in (args.a, args.b))
    na, nb = args.names
    for split in ("ind", "ood"):
        if split not in a or split not in b:
            sys.exit(f"compare_rollouts: split {split!r} missing from {args.a if split not in a else args.b}")
        sa, sb = a[split], b[split]
        means = {na: sa["model"]["truth"]["chamfer_mean"], nb: sb["model"]["truth"]["chamfer_mean"]}
        means |= {k: sa[k]["truth"]["chamfer_mean"] for k in TRIVIAL}
        print(f"{split}: " + ", ".join(f"{k} {v:.5g}" for k, v in means.items()))
        print(f"  {na} / {nb}: {interval(compare(sa, 'model', sb, 'model'))}")
        better = min(TRIVIAL, key=lambda k: sa[k]["truth"]["chamfer_mean"])
        for name, s in ((na, sa), (nb, sb)):
            print(f"  {name} / {better}: {interval(compare(s, 'model', sa, better))}")


if __name__ == "__main__":
    main()
