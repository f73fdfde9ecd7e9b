"""Stage upper_bound_report@<scene>: ours (the paper's setting, no correspondence)
against the correspondence upper bound (DPI-Net's setting, train_upper_bound@<scene>):
the horizon-mean Chamfer to the particles of both, paired trajectory by trajectory, and
their curves, in reports/upper_bound/<Scene>.md and a PNG beside it."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from intphys.cli import (  # noqa: E402
    load_or_exit,
    read_json_or_exit,
    require_file_or_exit,
    setup_logging,
    write_text_atomic,
)
from intphys.config import SCENES  # noqa: E402
from intphys.report import SPLIT_NAMES, SPLITS, plot_curves, read_curves, upper_bound_report, upper_bound_table  # noqa: E402

log = logging.getLogger("upper_bound")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scene", required=True, choices=SCENES)
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--ours", required=True, help="metrics/dynamics/<Scene>.json")
    ap.add_argument("--upper", required=True, help="metrics/upper_bound/<Scene>.json")
    ap.add_argument("--ours-curves", required=True, help="plots/dynamics/<Scene>")
    ap.add_argument("--upper-curves", required=True, help="plots/upper_bound/<Scene>")
    ap.add_argument("--report", required=True, help="reports/upper_bound/<Scene>.md (its PNG goes beside it)")
    args = ap.parse_args(argv)
    setup_logging()
    p = load_or_exit(args.params)
    ours, upper = read_json_or_exit(Path(args.ours)), read_json_or_exit(Path(args.upper))
    supervision = (ours.get("train", {}).get("supervision"), upper.get("train", {}).get("supervision"))
    if supervision != ("points", "particles"):
        log.error("%s and %s: trained with supervision %s and %s; expected points (ours) and particles (the upper "
                  "bound)", args.ours, args.upper, *supervision)  # fmt: skip
        raise SystemExit(2)
    curves = {}
    for x in SPLITS:
        for name, folder in (("ours", args.ours_curves), ("upper", args.upper_curves)):
            curves[name, x] = read_curves(require_file_or_exit(Path(folder) / f"chamfer_{x}.csv"))
    report = Path(args.report)
    figure = report.with_suffix(".png")
    plot_curves(figure, f"{args.scene}: Chamfer to the particles", [
        (SPLIT_NAMES[x], {"ours (no correspondence)": curves["ours", x]["model_truth"],
                          "upper bound (tracked particles)": curves["upper", x]["model_truth"],
                          "static, from the extracted points": curves["ours", x]["static_truth"]})
        for x in SPLITS], "L_c", log=True)  # fmt: skip
    text = upper_bound_report(args.scene, p, upper_bound_table(ours, upper), figure.name)
    write_text_atomic(report, text)
    log.info("%s: wrote %s and %s", args.scene, report, figure)


if __name__ == "__main__":
    main()
