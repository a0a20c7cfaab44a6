"""A bundle's metadata record (docs/contracts.md, 'Bundles'): the validated JSON item of every
bundle, and a summary of it read without JAX (`evagate inspect`). Loading the networks and
checking every array is `evagate.bundle.load_bundle`."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, ValidationError, field_validator

from evagate.errors import CheckpointError, InputError
from evagate.runtime.safe_files import check_tree

FORMAT_VERSION = 1
MAX_METADATA_BYTES = 64 * 1024 * 1024  # the JSON item is parsed whole
ITEMS = ("policy", "predictor")


class NetworkSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: str
    config: dict[str, Any]


class SuiteRef(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str
    sha256: str
    protocol_sha256: str


class ArrayRecord(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    sha256: str
    shape: list[int]
    dtype: str


Sha256 = Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{64}$")]


class TrainingRecord(BaseModel):
    """What made the bundle. Free-form, except `fitted_on`: the policies a fitted predictor may not
    be calibrated on (each counts as in its fit), read by `evagate calibrate`."""

    model_config = ConfigDict(extra="allow", frozen=True)
    fitted_on: list[Sha256] = Field(default_factory=list, max_length=1_000_000)


BundleKind = Literal["policy", "predictor", "pair"]


class BundleMetadata(BaseModel):
    """The JSON metadata item. `content_sha256` covers every other field."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    format_version: int
    bundle_kind: BundleKind
    env: dict[str, str]  # {"deployment": id, "assessment": id}
    observation_shape: list[int]
    action_space: dict[str, Any]
    policy: NetworkSpec | None = None
    predictor: NetworkSpec | None = None
    suite: SuiteRef | None = None
    training: dict[str, Any] | None = None
    calibration: dict[str, Any] | None = None
    versions: dict[str, str]
    arrays: dict[str, ArrayRecord]
    content_sha256: str = ""

    @field_validator("training")
    @classmethod
    def _training_ok(cls, value: dict[str, Any] | None) -> dict[str, Any] | None:
        if value is not None:
            TrainingRecord.model_validate(value)  # checked, kept as stored (its hash covers the dict)
        return value


def content_sha256(metadata: BundleMetadata) -> str:
    body = metadata.model_dump(mode="json", exclude={"content_sha256"})
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def read_metadata(path: str | Path) -> BundleMetadata:
    """A bundle's metadata item, validated and checked against its content hash, without JAX or
    orbax (the item is plain JSON). The arrays are not read: `load_bundle` checks each one."""
    path = Path(path)
    item = path / "metadata" / "metadata"
    try:
        check_tree(path)
        if not item.is_file():
            raise CheckpointError("not an evagate bundle (no metadata item)", file=str(path))
        check_tree(path / "metadata", max_bytes=MAX_METADATA_BYTES, what="bundle's metadata item")
    except InputError as exc:
        raise CheckpointError(exc.message, file=exc.file, field=exc.field) from None
    try:
        raw = json.loads(item.read_bytes())
    except ValueError:
        raise CheckpointError("metadata item is not JSON", file=str(path), field="metadata") from None
    try:
        metadata = BundleMetadata.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        raise CheckpointError(
            err["msg"], file=str(path), field="metadata." + ".".join(str(part) for part in err["loc"])
        ) from None
    if metadata.format_version != FORMAT_VERSION:
        raise CheckpointError(
            f"format version {metadata.format_version} is not supported (this evagate reads {FORMAT_VERSION})",
            file=str(path),
            field="metadata.format_version",
        )
    if content_sha256(metadata) != metadata.content_sha256:
        raise CheckpointError("metadata does not match its content hash", file=str(path), field="metadata")
    return metadata
