"""Assessment suites: the YAML contract of docs/contracts.md, validated by pydantic. No JAX here, so
`evagate suite validate` answers instantly.

A suite's identity is the SHA-256 of its canonical form plus the bytes of the files it names.
A second hash, the *protocol* hash, covers only what a predictor depends on (the deployment and
assessment sections and the start-state bytes), so that retuning the gate threshold does not
orphan a fitted predictor while changing a start state does.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Annotated, Any, Literal, Union

import numpy as np
import yaml
from pydantic import BaseModel, BeforeValidator, ConfigDict, Discriminator, Field, Tag, ValidationError, field_validator

from evagate.envs.ids import env_id_problem
from evagate.errors import InputError, SuiteError
from evagate.runtime.limits import MAX_START_STATES
from evagate.runtime.safe_files import load_npz, regular_file

SAME_ENV = "same"

# Limits on every size a suite can claim, checked before any JAX work (a suite is trusted, but a
# typo of 10**9 should be a one-line error, not an hour of rollouts or a memory blow-up).
MAX_SUITE_BYTES = 1024 * 1024
# Flow collections ([ or {) nested deeper than this are refused before the YAML parser sees them:
# the parser takes about a millisecond per level, so a 200 kB line of brackets would hold a gate
# for minutes. Brackets are counted everywhere (in quotes and comments too), so no quoting hides them.
MAX_FLOW_DEPTH = 64
MAX_HORIZON = 100_000
MAX_ROLLOUTS_PER_STATE = 1024
MAX_QUERY_STATES = 65_536
MAX_STATE_VALUES = 4096  # per inline start state
MAX_PARALLEL_ROLLOUTS = 65_536  # k x M assessment rollouts run side by side
MAX_ASSESSMENT_STEPS = 10_000_000  # k x M x H_A environment steps per assessment


def _yaml_float(text: str) -> str:
    """`text`, a number in exponent form, as YAML 1.1 reads a float: a dot and a signed exponent."""
    mantissa, exponent = f"{float(text):e}".split("e")
    mantissa = mantissa.rstrip("0")
    return f"{mantissa}0e{exponent}" if mantissa.endswith(".") else f"{mantissa}e{exponent}"


def _a_number(value: Any) -> Any:
    # pydantic reads true as 1 and '0.9' as 0.9 for a number: a suite with `horizon: true` would
    # run at horizon 1, and a quoted value is a typo to show, not to guess at
    if isinstance(value, bool):
        raise ValueError(f"expected a number, not the boolean {str(value).lower()}")
    if isinstance(value, str):
        if re.fullmatch(r"[-+]?([0-9]+\.?[0-9]*|\.[0-9]+)[eE][-+]?[0-9]+", value.strip()):
            # YAML 1.1 reads 1e3 and 1.0e3 as text: its floats need a dot and a signed exponent
            raise ValueError(
                f"expected a number, not the string {value!r} (YAML reads it as text: write {_yaml_float(value)})"
            )
        raise ValueError(f"expected a number, not the string {value!r}")
    return value


Count = Annotated[int, BeforeValidator(_a_number)]
Number = Annotated[float, BeforeValidator(_a_number)]
InlineStates = list[Annotated[list[Number], Field(max_length=MAX_STATE_VALUES)]]
# A file name or inline lists, told apart by the input's type, so that an error in an inline state
# is reported at that state (not as "should be a valid string" from the other branch).
StartStates = Annotated[
    Union[Annotated[str, Tag("file")], Annotated[InlineStates, Tag("inline")]],
    Discriminator(lambda value: "file" if isinstance(value, str) else "inline"),
]


class _Strict(BaseModel):
    # NaN and infinities are refused everywhere: a threshold of -inf would pass anything
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def _check_env_id(value: str) -> str:
    problem = env_id_problem(value)
    if problem:
        raise ValueError(problem)
    return value


class Deployment(_Strict):
    env: str = Field(description="deployment environment id, e.g. gymnax:Asterix-MinAtar")
    horizon: Count = Field(200, ge=1, le=MAX_HORIZON, description="general trajectory length H_D")
    gamma: Number = Field(0.99, ge=0.0, le=1.0, description="deployment discount")
    query_states: Count = Field(256, ge=1, le=MAX_QUERY_STATES, description="s_D ~ mu_D used to form J_hat")

    @field_validator("env")
    @classmethod
    def _env_ok(cls, value: str) -> str:
        return _check_env_id(value)


class Assessment(_Strict):
    env: str = Field(SAME_ENV, description="'same' or a separate assessment environment id")
    start_states: StartStates = Field(
        description="an .npz file of k stored states (relative to the suite) or inline lists"
    )
    horizon: Count = Field(10, ge=1, le=MAX_HORIZON, description="assessment horizon H_A")
    gamma: Number = Field(1.0, ge=0.0, le=1.0, description="assessment discount gamma_A")
    rollouts_per_state: Count = Field(
        1, ge=1, le=MAX_ROLLOUTS_PER_STATE, description="M: returns averaged over M rollouts"
    )

    @field_validator("env")
    @classmethod
    def _env_ok(cls, value: str) -> str:
        return value if value == SAME_ENV else _check_env_id(value)

    @field_validator("start_states")
    @classmethod
    def _states_ok(cls, value: Union[str, InlineStates]) -> Union[str, InlineStates]:
        if isinstance(value, str):
            if not value.endswith(".npz"):
                raise ValueError(f"'{value}' is not an .npz file")
            return value
        if not value:
            raise ValueError("at least one start state is needed")
        if len({len(row) for row in value}) != 1:
            raise ValueError("inline start states must all have the same length")
        return value


class PinnedPredictor(_Strict):
    path: str = Field(min_length=1, description="the predictor bundle, relative to the suite file")
    sha256: str = Field(
        pattern=r"^[0-9a-f]{64}$",
        description="its content sha256 (evagate inspect --sha256 prints it); a bundle with another is refused",
    )


class Gate(_Strict):
    threshold: Number = Field(description="value a candidate must reach")
    rule: Literal["lower-bound", "point"] = Field(
        "lower-bound",
        description="lower-bound: PASS iff J_hat - bound >= threshold; point: PASS iff J_hat > threshold (Eq. 57)",
    )
    confidence: Number = Field(0.95, gt=0.0, lt=1.0, description="confidence of the error bound")
    interval: Literal["lemma-3.2", "conformal"] = Field(
        "lemma-3.2",
        description="lemma-3.2: J_hat ± (zeta_hat + query margin); conformal: J_hat ± the split-conformal quantile "
        "of the calibration policies' |J - J_hat| (needs >= confidence / (1 - confidence) of them). "
        "The report shows both; this one decides.",
    )
    baseline_margin: Number = Field(
        0.0,
        ge=0.0,
        description="with assess --baseline: PASS only if the candidate's lower end (rule point: its J_hat) "
        ">= the baseline's J_hat minus this",
    )
    zeta_bound: Literal["order-statistic", "student-t"] = Field(
        "order-statistic",
        description="how zeta_hat bounds the candidate's zeta^2 from the calibration policies' squared errors: "
        "their order statistic (distribution-free) or a Student-t prediction bound (assumes normal errors)",
    )
    novelty_level: Number = Field(
        0.05,
        gt=0.0,
        lt=1.0,
        description="the novelty test refuses a candidate whose behaviour's conformal p-value against the "
        "calibration policies is at most this: the rate at which it refuses a candidate exchangeable with them",
    )
    accept_calibration: list[Literal["zoo", "held-out", "in-run", "in-sample"]] = Field(
        ["zoo", "held-out"],
        min_length=1,
        description="under lower-bound, the calibration provenances that may certify a candidate: zoo (a "
        "reference population), held-out (policies given to evagate calibrate), in-run (snapshots of the "
        "predictor's own training run), in-sample (the policies it was fitted on)",
    )
    predictor: PinnedPredictor | None = Field(
        None,
        description="the trusted predictor that judges candidates on this suite, pinned by its content hash; "
        "assess uses it when no --predictor is given, and refuses any other",
    )


class Suite(_Strict):
    """An assessment suite (docs/contracts.md, 'Suite (YAML)')."""

    name: str = Field(min_length=1)
    deployment: Deployment
    assessment: Assessment
    gate: Gate

    @property
    def assessment_env(self) -> str:
        return self.deployment.env if self.assessment.env == SAME_ENV else self.assessment.env


@dataclass(frozen=True)
class LoadedSuite:
    """A validated suite with its start-state arrays read and its hashes computed."""

    suite: Suite
    path: Path
    start_states: dict[str, np.ndarray] = field(repr=False)
    sha256: str
    protocol_sha256: str

    @property
    def num_start_states(self) -> int:
        return int(next(iter(self.start_states.values())).shape[0])


def _location(loc: tuple[Any, ...]) -> str:
    return ".".join(str(part) for part in loc) or "(top level)"


def _refuse_deep_flow(text: str) -> None:
    depth = 0
    for match in _FLOW_BRACKETS.finditer(text):
        depth = depth + 1 if match.group() in "[{" else max(depth - 1, 0)
        if depth > MAX_FLOW_DEPTH:
            raise yaml.parser.ParserError(None, None, f"nested more than {MAX_FLOW_DEPTH} levels deep", None)


_FLOW_BRACKETS = re.compile(r"[\[\]{}]")


def _refuse_aliases(text: str) -> None:
    """An alias (`*name`) lets a few lines expand to a huge document: refuse any. Parsing yields
    events only; nothing is constructed."""
    for event in yaml.parse(text, Loader=yaml.SafeLoader):
        if isinstance(event, yaml.AliasEvent):
            raise yaml.parser.ParserError(None, None, "aliases (*name) are not allowed in a suite", event.start_mark)


def _refuse_duplicate_keys(text: str) -> None:
    """A key given twice in one mapping: YAML keeps the last silently, so a reviewer reading the
    first would approve a suite that does something else."""
    stack = [yaml.compose(text, Loader=yaml.SafeLoader)]
    while stack:
        node = stack.pop()
        if isinstance(node, yaml.MappingNode):
            seen: set[str] = set()
            for key, value in node.value:
                if isinstance(key, yaml.ScalarNode):
                    if key.value in seen:
                        raise yaml.parser.ParserError(None, None, f"key '{key.value}' is given twice", key.start_mark)
                    seen.add(key.value)
                stack.append(value)
        elif isinstance(node, yaml.SequenceNode):
            stack.extend(node.value)


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        regular_file(path, MAX_SUITE_BYTES, what="suite file")
    except InputError as exc:
        raise SuiteError(exc.message, file=str(path)) from None
    try:
        text = path.read_text()
        _refuse_deep_flow(text)
        _refuse_aliases(text)
        _refuse_duplicate_keys(text)
        data = yaml.safe_load(text)
    except RecursionError:
        raise SuiteError("nested too deeply", file=str(path)) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else None
        problem = getattr(exc, "problem", None) or "malformed YAML"
        raise SuiteError(f"malformed YAML: {problem}", file=str(path), field=where) from exc
    except UnicodeDecodeError as exc:
        raise SuiteError("not a text file", file=str(path)) from exc
    if not isinstance(data, dict):
        raise SuiteError("a suite must be a YAML mapping", file=str(path))
    return data


def parse_suite(path: Path) -> Suite:
    data = _read_yaml(path)
    try:
        return Suite.model_validate(data)
    except ValidationError as exc:
        problems = [(_location(err["loc"]), err["msg"].removeprefix("Value error, ")) for err in exc.errors()]
        field_name, message = problems[0]
        error = SuiteError(message, file=str(path), field=field_name)
        error.problems = problems  # every field, for a one-line-per-field listing
        raise error from None


def _read_states_file(suite_path: Path, relative: str) -> tuple[dict[str, np.ndarray], bytes]:
    states_path = Path(os.path.normpath(suite_path.parent / relative))  # not resolved: a link is refused
    where = dict(file=str(suite_path), field="assessment.start_states")
    if not os.path.lexists(states_path):
        raise SuiteError(f"start-state file '{relative}' not found", **where)
    try:
        arrays = load_npz(states_path, "assessment.start_states")
    except InputError as exc:
        raise SuiteError(f"start-state file '{relative}': {exc.message}", **where) from None
    raw = states_path.read_bytes()
    if not arrays:
        raise SuiteError(f"start-state file '{relative}' holds no arrays", **where)
    for key, array in arrays.items():
        if array.dtype.kind not in "biuf":
            raise SuiteError(
                f"array '{key}' of '{relative}' holds {array.dtype} values; start states are numbers", **where
            )
        if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
            raise SuiteError(f"array '{key}' of '{relative}' holds NaN or infinite values", **where)
    leading = {a.shape[0] if a.ndim else None for a in arrays.values()}
    if len(leading) != 1 or None in leading:
        raise SuiteError(
            f"arrays in '{relative}' must share one leading axis of k states (found {sorted(map(str, leading))})",
            **where,
        )
    if leading == {0}:
        raise SuiteError(f"start-state file '{relative}' holds no start states (k = 0)", **where)
    return arrays, raw


def check_costs(suite: Suite, path: Path, k: int) -> None:
    """Refuse an assessment whose size is over the limits, naming the field and the limit."""
    a = suite.assessment
    where = dict(file=str(path))
    if k > MAX_START_STATES:
        raise SuiteError(f"{k} start states (at most {MAX_START_STATES})", **where, field="assessment.start_states")
    if k * a.rollouts_per_state > MAX_PARALLEL_ROLLOUTS:
        raise SuiteError(
            f"k x M = {k} x {a.rollouts_per_state} rollouts side by side (at most {MAX_PARALLEL_ROLLOUTS:,})",
            **where,
            field="assessment.rollouts_per_state",
        )
    steps = k * a.rollouts_per_state * a.horizon
    if steps > MAX_ASSESSMENT_STEPS:
        raise SuiteError(
            f"k x M x H_A = {steps:,} environment steps per assessment (at most {MAX_ASSESSMENT_STEPS:,})",
            **where,
            field="assessment.horizon",
        )


def _digest(parts: list[bytes]) -> str:
    sha = hashlib.sha256()
    for part in parts:
        sha.update(len(part).to_bytes(8, "little"))
        sha.update(part)
    return sha.hexdigest()


def _canonical(data: Any) -> bytes:
    return json.dumps(data, sort_keys=True, separators=(",", ":")).encode()


def load_suite(path: str | Path) -> LoadedSuite:
    """Read, validate and hash a suite. Raises `SuiteError` naming the file and field."""
    path = Path(path)
    suite = parse_suite(path)
    start = suite.assessment.start_states
    protocol_files: list[bytes] = []
    if isinstance(start, str):
        arrays, file_bytes = _read_states_file(path, start)
        files = [start.encode(), file_bytes]
        protocol_files = [PurePosixPath(start).name.encode(), file_bytes]
    else:
        arrays, files = {"inline": np.asarray(start, dtype=np.float64)}, []
    check_costs(suite, path, int(next(iter(arrays.values())).shape[0]))
    dumped = suite.model_dump(mode="json")
    protocol = {key: dumped[key] for key in ("deployment", "assessment")}
    if isinstance(start, str):
        # The protocol names the start-state file without the folder it is reached through: the same
        # bytes reached by an absolute path, or from a suite moved elsewhere, are the same protocol.
        protocol["assessment"] = {**protocol["assessment"], "start_states": PurePosixPath(start).name}
    return LoadedSuite(
        suite=suite,
        path=path,
        start_states=arrays,
        sha256=_digest([_canonical(dumped), *files]),
        protocol_sha256=_digest([_canonical(protocol), *protocol_files]),
    )


def suite_json_schema() -> dict[str, Any]:
    return Suite.model_json_schema()
