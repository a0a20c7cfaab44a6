"""A bundle's metadata record (docs/contracts.md, 'Bundles'): the validated JSON item of every
bundle, and a summary of it read without JAX (`evagate inspect`). Loading the networks and
checking every array is `evagate.bundle.load_bundle`."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, ValidationError, field_validator

from evagate.errors import CheckpointError, InputError
from evagate.runtime.safe_files import check_tree

FORMAT_VERSION = 1
MAX_METADATA_BYTES = 64 * 1024 * 1024  # the JSON item is parsed whole
MAX_METADATA_DEPTH = 64  # nested objects and lists: deeper JSON is refused before it is walked
MAX_ARRAY_BYTES = 256 * 1024 * 1024  # all arrays of one bundle, as its metadata lists them, decompressed
MAX_ARRAY_DIMENSIONS = 8
MAX_ARRAY_AXIS = 2**31 - 1  # one axis's length: larger claims are refused before any size is computed
ITEMS = ("policy", "predictor")
NUMERIC_KINDS = "biuf"  # bool, signed and unsigned integers, floats: what a network's arrays may hold


class NetworkSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    # a registered name, or DISTRIBUTION/NAME for a plugin kind; error messages quote it
    kind: Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}(/[A-Za-z0-9_.\-]{1,64})?$")]
    config: dict[str, Any]

    @field_validator("config")
    @classmethod
    def _config_ok(cls, value: dict[str, Any]) -> dict[str, Any]:
        if "kind" in value:
            raise ValueError("a network's config may not set 'kind' (it is the spec's own field)")
        return value


class SuiteRef(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str
    sha256: str
    protocol_sha256: str


class ArrayRecord(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    sha256: str
    shape: Annotated[list[Annotated[int, Field(ge=0, le=MAX_ARRAY_AXIS)]], Field(max_length=MAX_ARRAY_DIMENSIONS)]
    dtype: str

    @field_validator("dtype")
    @classmethod
    def _dtype_ok(cls, value: str) -> str:
        import numpy as np

        try:
            dtype = np.dtype(value)
        except TypeError:
            raise ValueError(f"'{value[:32]}' is not a dtype") from None
        if dtype.kind not in NUMERIC_KINDS or dtype.itemsize > 8:
            raise ValueError(f"dtype {dtype} is not a network's (booleans, integers or floats of at most 64 bits)")
        return value

    @property
    def nbytes(self) -> int:
        import numpy as np

        # Python integers: a product of claimed axes in int64 could wrap round to a small or negative size.
        return math.prod(self.shape) * np.dtype(self.dtype).itemsize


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

    @field_validator("arrays")
    @classmethod
    def _arrays_ok(cls, value: dict[str, ArrayRecord]) -> dict[str, ArrayRecord]:
        # Every listed array belongs to an item that is restored and checked; a record of no item
        # would count towards nothing and be compared with nothing.
        for name in value:
            if name.partition("/")[0] not in ITEMS or not name.partition("/")[2]:
                raise ValueError(f"array '{name[:64]}' is in none of the items {list(ITEMS)}")
        return value

    @field_validator("training")
    @classmethod
    def _training_ok(cls, value: dict[str, Any] | None) -> dict[str, Any] | None:
        if value is not None:
            TrainingRecord.model_validate(value)  # checked, kept as stored (its hash covers the dict)
        return value


def content_sha256(metadata: BundleMetadata) -> str:
    body = metadata.model_dump(mode="json", exclude={"content_sha256"})
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


class DuplicateKey(ValueError):
    def __init__(self, key: str) -> None:
        super().__init__(key)
        self.key = key


def _refuse_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """A JSON object's members, refusing a key given twice: Python's parser keeps the last one
    silently, another reader may keep the first."""
    seen: dict[str, Any] = {}
    for key, value in pairs:
        if key in seen:
            raise DuplicateKey(key[:80])
        seen[key] = value
    return seen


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
        raw = json.loads(item.read_bytes(), object_pairs_hook=_refuse_duplicate_keys)
        too_deep = json_depth(raw) > MAX_METADATA_DEPTH
    except DuplicateKey as exc:
        raise CheckpointError(
            f"metadata gives the key '{exc.key}' twice (a reader keeping the first would see another bundle)",
            file=str(path),
            field="metadata",
        ) from None
    except ValueError:
        raise CheckpointError("metadata item is not JSON", file=str(path), field="metadata") from None
    except RecursionError:  # past the parser's own depth
        too_deep = True
    if too_deep:
        raise CheckpointError(
            f"metadata nests objects and lists deeper than {MAX_METADATA_DEPTH}", file=str(path), field="metadata"
        )
    try:
        metadata = BundleMetadata.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        raise CheckpointError(
            err["msg"], file=str(path), field=".".join(["metadata", *(str(part) for part in err["loc"])])
        ) from None
    if metadata.format_version != FORMAT_VERSION:
        raise CheckpointError(
            f"format version {metadata.format_version} is not supported (this evagate reads {FORMAT_VERSION})",
            file=str(path),
            field="metadata.format_version",
        )
    if content_sha256(metadata) != metadata.content_sha256:
        raise CheckpointError("metadata does not match its content hash", file=str(path), field="metadata")
    declared = sum(record.nbytes for record in metadata.arrays.values())
    if declared > MAX_ARRAY_BYTES:
        raise CheckpointError(
            f"its arrays hold {declared / 2**20:,.6g} MiB; a bundle may hold at most {MAX_ARRAY_BYTES / 2**20:,.0f} MiB",
            file=str(path),
            field="metadata.arrays",
        )
    return metadata


def json_depth(value: Any) -> int:
    """How deeply parsed JSON nests objects and lists (a scalar: 0), walked without recursion."""
    deepest, stack = 0, [(value, 0)]
    while stack:
        node, depth = stack.pop()
        if isinstance(node, dict | list):
            depth += 1
            deepest = max(deepest, depth)
            if depth > MAX_METADATA_DEPTH:
                return depth
            stack.extend((child, depth) for child in (node.values() if isinstance(node, dict) else node))
    return deepest
