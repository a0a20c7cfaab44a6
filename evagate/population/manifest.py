"""A zoo on disk: `zoo.json` (its manifest, validated on read) and each member's measurement
(`.npz`, checked against the manifest's hash). The zoo itself is built by `evagate.population.zoo`."""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from evagate.errors import CheckpointError, InputError
from evagate.evaluation.measure import SuiteContext
from evagate.evaluation.records import MAX_ENTRY_VALUES, PolicyRecord
from evagate.runtime.atomic import write_bytes_atomic, write_text_atomic
from evagate.runtime.safe_files import load_npz

ZOO_FORMAT = 1
MANIFEST = "zoo.json"
Split = Literal["fit", "calibration", "test"]
SPLITS: tuple[str, ...] = get_args(Split)
# A zoo file is read by every fit and calibrate: the most members and the largest measurement it may claim.
MAX_MEMBERS = 10_000
MAX_MEASUREMENT_BYTES = 256 * 1024 * 1024
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


class ZooMember(BaseModel):
    """One member as `zoo.json` records it."""

    model_config = ConfigDict(extra="ignore")
    group: str
    split: Split
    origin: dict[str, Any]
    bundle: str  # policies/NAME.ckpt, relative to the zoo folder
    sha256: str
    measurement: str  # measurements/NAME.npz
    measurement_sha256: str
    value: FiniteFloat  # Monte Carlo J
    value_se: FiniteFloat = Field(ge=0)
    episodes: int = Field(ge=0)
    assessment_returns: list[FiniteFloat] = Field(max_length=MAX_ENTRY_VALUES)

    @field_validator("bundle", "measurement")
    @classmethod
    def _inside_the_zoo(cls, path: str) -> str:
        parts = Path(path).parts
        if not parts or Path(path).is_absolute() or ".." in parts:
            raise ValueError("must be a path inside the zoo folder")
        return path


class ZooManifest(BaseModel):
    """`zoo.json`: what the zoo was built for and one record per member. Members are added as
    they are measured; everything else is fixed when the zoo is started."""

    model_config = ConfigDict(extra="ignore")
    format: Literal[1]
    suite: str
    protocol_sha256: str
    recipe: dict[str, Any]
    seed: int
    members: dict[str, ZooMember]  # at most MAX_MEMBERS, checked before validation (`read_manifest`)
    remeasured_from: str | None = None  # the zoo whose deployment samples this one kept

    def identity(self) -> dict[str, Any]:
        return {key: getattr(self, key) for key in ("suite", "protocol_sha256", "recipe", "remeasured_from")}

    def names(self, split: str) -> list[str]:
        return sorted(name for name, member in self.members.items() if member.split == split)


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_manifest(folder: Path, manifest: ZooManifest) -> None:
    body = manifest.model_dump(mode="json", exclude_none=True)
    write_text_atomic(folder / MANIFEST, json.dumps(body, indent=1, sort_keys=True) + "\n")


def save_measurement(path: Path, record: PolicyRecord) -> None:
    arrays: dict[str, np.ndarray] = {
        "start_obs": np.asarray(record.start_obs, np.float32),
        "assessment_returns": np.asarray(record.assessment_returns, np.float64),
        "query_obs": np.asarray(record.query_obs, np.float32),
        "deployment_returns": np.asarray(record.deployment_returns, np.float64),
        "gate_query_obs": np.asarray(record.gate_query_obs, np.float32),
    }
    if record.fingerprint is not None:
        arrays["fingerprint"] = np.asarray(record.fingerprint, np.float64)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)  # type: ignore[arg-type]  # numpy's stub checks **arrays against allow_pickle
    write_bytes_atomic(path, buffer.getvalue())


def read_manifest(folder: Path) -> ZooManifest:
    path = Path(folder) / MANIFEST
    if not path.is_file():
        raise InputError("is not a zoo (no zoo.json)", file=str(folder))
    if path.stat().st_size > 64 * 1024 * 1024:
        raise InputError("is larger than 64 MiB", file=str(path))
    try:
        raw = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"is not valid JSON ({exc})", file=str(path)) from None
    if not isinstance(raw, dict) or raw.get("format") != ZOO_FORMAT:
        raise InputError(f"is not a format-{ZOO_FORMAT} zoo manifest", file=str(path), field="format")
    members = raw.get("members")
    if isinstance(members, dict) and len(members) > MAX_MEMBERS:
        raise InputError(f"must map at most {MAX_MEMBERS} member names to records", file=str(path), field="members")
    try:
        return ZooManifest.model_validate(raw)
    except ValidationError as exc:
        error = exc.errors()[0]
        where = ".".join(str(part) for part in error["loc"])
        raise InputError(error["msg"], file=str(path), field=where) from None


def check_zoo_fits(manifest: ZooManifest, ctx: SuiteContext, folder: Path) -> None:
    if manifest.protocol_sha256 != ctx.loaded.protocol_sha256:
        raise InputError(
            f"was measured on suite '{manifest.suite}' with another deployment/assessment protocol "
            f"than {ctx.loaded.path}",
            file=str(Path(folder) / MANIFEST),
            field="protocol_sha256",
        )


def member_bundle(folder: Path, manifest: ZooManifest, name: str) -> Any:
    """A member's policy bundle, checked against the content hash the manifest recorded when the
    member was measured: a bundle replaced since would be measured under another policy's J."""
    from evagate.bundle import load_bundle  # orbax loads only when a bundle does

    member = manifest.members[name]
    path = Path(folder) / member.bundle
    bundle = load_bundle(path)
    if bundle.sha256 != member.sha256:
        raise CheckpointError(
            f"is not the bundle the zoo measured (sha256 {bundle.sha256[:12]}..., recorded {member.sha256[:12]}...)",
            file=str(path),
        )
    return bundle


def member_record(folder: Path, manifest: ZooManifest, name: str) -> PolicyRecord:
    """A member's measurement, checked against the manifest's hash, as `evagate.evaluation.fit.policy_record` gives it."""
    member = manifest.members[name]
    path = Path(folder) / member.measurement
    where = dict(file=str(path))
    if not path.is_file():
        raise InputError("is missing", **where)
    if path.stat().st_size > MAX_MEASUREMENT_BYTES:
        raise InputError("is larger than the zoo's limit", **where)
    if file_sha256(path) != member.measurement_sha256:
        raise CheckpointError("fails its SHA-256 check (the file was modified or damaged)", **where)
    arrays = load_npz(path, max_bytes=MAX_MEASUREMENT_BYTES)
    missing = {"deployment_returns", "assessment_returns", "start_obs", "query_obs", "gate_query_obs"} - set(arrays)
    if missing:
        raise InputError(f"lacks arrays {sorted(missing)}", **where)
    try:
        return PolicyRecord(
            checkpoint=f"{Path(folder).name}/{member.bundle}",
            sha256=member.sha256,
            assessment_returns=arrays["assessment_returns"],
            fingerprint=arrays.get("fingerprint"),
            start_obs=arrays["start_obs"],
            query_obs=arrays["query_obs"],
            gate_query_obs=arrays["gate_query_obs"],
            deployment_returns=arrays["deployment_returns"],
        )
    except ValueError as exc:
        raise InputError(f"holds arrays of inconsistent shapes: {exc}", **where) from None
