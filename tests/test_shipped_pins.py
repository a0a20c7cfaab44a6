"""The shipped suites' pins, read from the files without JAX: each pinned predictor is on disk with
the pinned content hash, is tied to its suite's protocol, and carries a calibration whose provenance
the suite accepts, so `evagate assess CANDIDATE --suite suites/X.yaml` is judged by the reviewed
predictor and, under a lower-bound rule, can certify a candidate."""

from __future__ import annotations

from pathlib import Path

import pytest

from conftest import ROOT
from evagate.bundle_metadata import read_metadata
from evagate.gate.calibration_record import Calibration
from evagate.suite import load_suite

SUITES = sorted((ROOT / "suites").glob("*.yaml"))
# The reproduction's Breakout and Asterix suites at H_A 30 name their predictor on the command line
# (docs/threat-model.md); every other shipped suite pins its gate.
UNPINNED = {"breakout-h30.yaml", "asterix-h30.yaml"}


def test_every_shipped_suite_but_the_documented_ones_pins_its_predictor():
    unpinned = {path.name for path in SUITES if load_suite(path).suite.gate.predictor is None}
    assert unpinned == UNPINNED
    assert {"halfcheetah.yaml", "halfcheetah-designed.yaml", "ant-designed.yaml"} <= {p.name for p in SUITES}


@pytest.mark.parametrize("path", [p for p in SUITES if p.name not in UNPINNED], ids=lambda p: p.name)
def test_a_pinned_predictor_is_the_reviewed_bundle_of_its_suite(path: Path):
    loaded = load_suite(path)
    pin = loaded.suite.gate.predictor
    metadata = read_metadata(path.parent / pin.path)  # checks the metadata against its own content hash
    assert metadata.content_sha256 == pin.sha256, "the pin is stale: update it with evagate inspect --sha256"
    assert metadata.predictor is not None and metadata.bundle_kind in ("predictor", "pair")
    assert metadata.suite.protocol_sha256 == loaded.protocol_sha256
    if loaded.suite.gate.rule == "lower-bound":  # a point rule (the gridworld example) certifies no bound
        calibration = Calibration.from_metadata(metadata.calibration, str(pin.path))
        assert calibration.provenance in loaded.suite.gate.accept_calibration, calibration.provenance
        assert calibration.policies >= 20  # a finite 95% order statistic needs ceil((n + 1) 0.95) <= n
