"""Redraw every shipped gate's calibration plot from the record in its bundle, as `evagate
calibrate --plot` draws it, without measuring anything again:

    python benchmarks/calibration_plots.py

Each `policies/*/*gate.ckpt` is drawn against its suite (`suites/NAME.yaml`, NAME from the
bundle's metadata): J_hat as the gate computes it against each calibration policy's Monte Carlo J,
with both intervals at the suite's confidence. Writes benchmarks/results/BUNDLE.calibration.png.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parents[1])]  # this checkout's code
from _common import RESULTS, ROOT  # noqa: E402


def main() -> None:
    from evagate.bundle_metadata import read_metadata
    from evagate.gate.calibration_record import Calibration
    from evagate.report.plot import calibration_plot
    from evagate.suite import load_suite

    for bundle in sorted(ROOT.glob("policies/*/*gate.ckpt")):
        metadata = read_metadata(bundle)
        assert metadata.suite is not None and metadata.calibration is not None, bundle
        gate = load_suite(ROOT / "suites" / f"{metadata.suite.name}.yaml").suite.gate
        record = Calibration.from_metadata(metadata.calibration, str(bundle))
        png = RESULTS / f"{bundle.name.removesuffix('.ckpt')}.calibration.png"
        calibration_plot(
            [(entry.value, entry.gate_estimate) for entry in record.entries],
            record.half_widths(gate.confidence, gate.zeta_bound),
            gate.threshold,
            png,
            f"{bundle.name} on {metadata.suite.name}:\n{len(record.entries)} {record.provenance} "
            f"calibration policies, {gate.confidence:.0%}",
        )
        print(f"wrote {png.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
