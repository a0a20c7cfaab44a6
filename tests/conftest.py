"""Shared fixtures: paths to the shipped examples and an in-process CLI runner.

Compiled rollout kernels are cached per (env, policy, horizon) inside `evagate.envs.rollout`, so
running the CLI in-process many times compiles each kernel once for the whole session."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import pytest
from typer.testing import CliRunner

ROOT = Path(__file__).resolve().parent.parent
ASSETS = Path(__file__).resolve().parent / "assets"
GRIDWORLD = ROOT / "policies" / "gridworld"
GRIDWORLD_SUITE = ROOT / "suites" / "gridworld.yaml"
PREDICTOR = GRIDWORLD / "predictor.ckpt"

# The CLI keeps a persistent compilation cache; the tests' goes to a folder of their own, never the
# user's ~/.cache. One folder serves the whole run: the xdist workers inherit the controller's
# environment, so a kernel one worker compiled (a shipped suite's assessment, say) is read by the
# other instead of compiled again (JAX writes its cache entries atomically).
_RUN_CACHE = "EVAGATE_TEST_RUN_CACHE_DIR"
if _RUN_CACHE not in os.environ:  # made once, by the controller: its workers inherit the variable
    os.environ[_RUN_CACHE] = tempfile.mkdtemp(prefix="evagate-test-cache-")
os.environ["EVAGATE_CACHE_DIR"] = os.environ[_RUN_CACHE]

# The suite compiles a few hundred programs and runs most of them for a handful of steps, so XLA's
# optimisation costs more than it saves. Without LLVM's optimisation a Brax zoo build compiled in
# half the time (110 s -> 56 s here); XLA:CPU's older loop emitters (`use_fusion_emitters=false`)
# then compile a Brax training update in 7-11 s instead of 11-18 s, and the whole suite's test time
# fell from about 1240 s to 790 s. (At XLA's defaults they make plain A2C slower, so the product
# keeps the defaults.) EVAGATE_TEST_FULL_OPTIMIZATION=1 keeps XLA's defaults in the tests too.
# Subprocesses inherit the flags with the environment.
TEST_XLA_FLAGS = (
    "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true --xla_cpu_use_fusion_emitters=false"
)
if not os.environ.get("EVAGATE_TEST_FULL_OPTIMIZATION") and TEST_XLA_FLAGS not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()

# XLA's defaults for one program, whatever the flags: a test that runs one program for many steps
# (a statistical check over a thousand runs) gains more from optimisation than it costs to compile.
FULL_OPTIMIZATION = {
    "xla_backend_optimization_level": 3,
    "xla_llvm_disable_expensive_passes": False,
    "xla_cpu_use_fusion_emitters": True,
}


def compiled_with_full_optimization(fn, *args):
    """`jax.jit(fn)` compiled for `args` with XLA's default optimisation."""
    import jax

    return jax.jit(fn).lower(*args).compile(FULL_OPTIMIZATION)


def _kept_caches() -> tuple[object, ...]:
    """Caches that hold no compiled code, kept across modules: a Brax environment is built once per
    id in a process (a Brax suite's first build took about 5 s here) and holds arrays only."""
    import sys

    brax_env = sys.modules.get("evagate.envs.brax_env")
    return (brax_env._brax_environment,) if brax_env is not None else ()


def release_compiled_kernels() -> None:
    """Drop every compiled kernel JAX and evagate hold. Each XLA:CPU executable keeps memory
    mappings of its own, and one process compiling the whole suite's kernels ran into the kernel's
    limit on mappings (vm.max_map_count) and aborted inside a compilation."""
    import gc
    import sys

    import jax

    jax.clear_caches()
    kept = _kept_caches()
    for name, module in list(sys.modules.items()):
        if name == "evagate" or name.startswith("evagate."):
            for value in list(vars(module).values()):
                if any(value is cache for cache in kept):
                    continue
                if callable(getattr(value, "cache_clear", None)) and hasattr(value, "cache_info"):
                    value.cache_clear()  # functools caches of compiled functions
    training = sys.modules.get("evagate.train.driver")
    if training is not None:
        training.clear_compiled_updates()
    gc.collect()
    _return_freed_memory()


def _libc_malloc_trim():
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    libc = ctypes.CDLL(name) if name else None
    return getattr(libc, "malloc_trim", None)


_MALLOC_TRIM = _libc_malloc_trim()


def _return_freed_memory() -> None:
    """Hand the heap's free pages back to the system (glibc keeps them otherwise): after a module
    that compiled Brax programs the process holds about 2 GB of which 1.4 GB is free."""
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)


# XLA frees most of what it allocated to compile a program when it is done, but glibc keeps the
# pages: one Brax training program left 700 MB of free heap in the process. Returning them after
# each long compilation keeps a worker near what it really holds (measured on the Brax zoo test:
# 1.1 GB instead of 1.9 GB after its training program compiled), so the two workers' peaks add up
# to less. Short compilations are left alone: trimming costs a walk over the heap.
LONG_COMPILE_SECONDS = 1.0


def _trim_after_long_compiles(event: str, duration: float, **_: object) -> None:
    if event == "/jax/core/compile/backend_compile_duration" and duration >= LONG_COMPILE_SECONDS:
        _return_freed_memory()


@pytest.fixture(autouse=True, scope="session")
def _watch_compilations():
    """In the process that runs the tests (not in pytest-xdist's controller, which never imports JAX)."""
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_trim_after_long_compiles)


def _footprint() -> tuple[int, int] | None:
    """(memory mappings, resident bytes) of this process, or None without /proc."""
    try:
        with open("/proc/self/maps", "rb") as maps:
            mappings = sum(1 for _ in maps)
        with open("/proc/self/statm") as statm:
            resident = int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError):
        return None
    return mappings, resident


# A worker releases its compiled kernels once it holds more than this, checked after every test
# and at every module's end. Each XLA:CPU executable keeps memory mappings of its own: the shipped
# gates' floor module alone grew a worker to 14,000 mappings and 2.6 GB when kernels were released
# only at a module's end, while a worker that has just released holds about 1,750 and 0.8 GB.
# Releasing costs a walk over the heap (0.1-3 s), so a module that compiled little keeps its kernels
# for the next one. Without /proc the kernels go at each module's end. Over the whole suite the two
# workers' peak summed PSS fell from 3.7 GB (released at each module's end) to 2.8 GB.
KEPT_MAPPINGS = 6_000
KEPT_RESIDENT_BYTES = 1_300_000_000


def _release_if_large(module_end: bool) -> None:
    footprint = _footprint()
    if footprint is None:
        if module_end:
            release_compiled_kernels()
        return
    mappings, resident = footprint
    if mappings > KEPT_MAPPINGS or resident > KEPT_RESIDENT_BYTES:
        release_compiled_kernels()


@pytest.fixture(autouse=True)
def _release_kernels_when_large():
    yield
    _release_if_large(module_end=False)


@pytest.fixture(autouse=True, scope="module")
def _release_kernels_after_large_modules():
    yield
    _release_if_large(module_end=True)


# Modules by their measured time alone, longest first. The whole suite runs on one worker per core
# (pytest-xdist, `-n 2 --dist loadgroup`); a worker takes a whole module (its module and session
# fixtures are built once), and handing out the longest first keeps the two workers' ends close.
LONGEST_FIRST = (
    "test_zoo.py",
    "test_train.py",
    "test_gate_floor.py",
    "test_devices.py",
    "test_brax_train.py",
    "test_ope.py",
    "test_brax_cli.py",
    "test_packaging.py",
    "test_population.py",
    "test_ope_cli.py",
    "test_cli.py",
    "test_penalty_gradient.py",
    "test_compile_cache.py",
    "test_minatar_bundles.py",
    "test_pairing.py",
    "test_compiler_options.py",
    "test_certification.py",
    "test_brax_env.py",
    "test_static_specs.py",
    "test_gymnasium_cli.py",
    "test_networks.py",
    "test_readme.py",
    "test_gymnax_env.py",
    "test_import.py",
)


def pytest_sessionfinish(session, exitstatus):
    """The run's cache folder goes when the run ends (the controller's end: its workers are done)."""
    if not hasattr(session.config, "workerinput"):
        shutil.rmtree(os.environ[_RUN_CACHE], ignore_errors=True)


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Whole modules in `LONGEST_FIRST` order, each one xdist group (before xdist names the groups)."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: modules stay whole
    for item in items:
        if not item.get_closest_marker("xdist_group"):
            item.add_marker(pytest.mark.xdist_group(item.path.name))


@pytest.fixture(scope="session")
def runner() -> CliRunner:
    return CliRunner()


@pytest.fixture
def cli(runner):
    """Invoke `evagate ARGS...` in-process; returns the click Result (exit_code, stdout, stderr)."""
    from evagate.cli import app

    def invoke(*args: object):
        return runner.invoke(app, [str(arg) for arg in args], env={"COLUMNS": "200", "NO_COLOR": "1"})

    return invoke


@pytest.fixture
def bundle_copy(tmp_path):
    """Copy a shipped bundle into tmp_path, so a test can damage it."""

    def copy(name: str) -> Path:
        dst = tmp_path / name
        shutil.copytree(GRIDWORLD / name, dst)
        return dst

    return copy


def data_files(bundle: Path, item: str) -> list[Path]:
    """The files orbax reads an item's array bytes from."""
    return sorted(p for p in (bundle / item / "d").iterdir() if p.is_file())


@pytest.fixture(autouse=True)
def _no_rich_colour(monkeypatch):
    monkeypatch.setenv("NO_COLOR", "1")
    monkeypatch.setenv("COLUMNS", os.environ.get("COLUMNS", "200"))


def register_failing_cartpole(name: str, steps_before_failure: int, message: str) -> str:
    """Register `gymnasium:<name>`: gymnasium's CartPole whose `step` raises ConnectionError(message)
    after `steps_before_failure` steps (a real system that fails mid-rollout), with CartPole's
    state hook. -> the evagate env id."""
    import gymnasium
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv

    from evagate.envs.gymnasium_env import BUILTIN_HOOKS, register_state_hook

    class FailingCartPole(CartPoleEnv):
        def step(self, action):
            self.calls = getattr(self, "calls", 0) + 1
            if self.calls > steps_before_failure:
                raise ConnectionError(message)
            return super().step(action)

    gymnasium.register(name, entry_point=FailingCartPole, max_episode_steps=500)
    register_state_hook(name, BUILTIN_HOOKS["CartPole-v1"])
    return f"gymnasium:{name}"


def suite_variant(tmp_path: Path, suite: Path, **gate) -> Path:
    """A copy of `suite` in tmp_path with gate settings replaced (`predictor=None` drops the pinned
    predictor); its start-state file is copied beside it under the same name, so the protocol hash
    (and every predictor fitted on it) still fits, and a pinned predictor's path is made absolute."""
    import yaml

    data = yaml.safe_load(Path(suite).read_text())
    data["gate"].update(gate)
    if data["gate"].get("predictor") is None:
        data["gate"].pop("predictor", None)
    else:
        pin = data["gate"]["predictor"]
        pin["path"] = str((Path(suite).parent / pin["path"]).resolve())
    start = data["assessment"]["start_states"]
    if isinstance(start, str):
        shutil.copy(Path(suite).parent / start, tmp_path / start)
    path = tmp_path / Path(suite).name
    path.write_text(yaml.safe_dump(data))
    return path


def pinned(bundle: Path) -> list:
    """`--predictor BUNDLE --predictor-sha256 ITS_HASH`: the CLI arguments with which a bundle may
    judge itself (a candidate's own predictor judges it only when pinned)."""
    from evagate.bundle import load_bundle

    return ["--predictor", bundle, "--predictor-sha256", load_bundle(bundle).sha256]


def gridworld_policy_metadata(table, training=None):
    """Metadata of a tabular G.1 policy bundle (deployment 4x4, assessment 2x2)."""
    from evagate.bundle import make_metadata
    from evagate.envs.gridworld import DEPLOY_4X4
    from evagate.paper.gridworld_policies import GRIDWORLD_POLICY

    return make_metadata(
        bundle_kind="policy",
        env={"deployment": DEPLOY_4X4.env_id, "assessment": "gridworld:assess-2x2"},
        observation_shape=DEPLOY_4X4.observation_shape,
        action_space=DEPLOY_4X4.action_space,
        policy=GRIDWORLD_POLICY,
        policy_params={"table": table},
        training=training,
    )


@pytest.fixture(scope="session")
def record_validator():
    """A JSON Schema validator of every record kind, from `evagate report schema`'s schema."""
    import jsonschema

    from evagate.report.schema import record_schema

    schema = record_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


@pytest.fixture(autouse=True)
def _written_records_match_the_schema(request):
    """Every evagate record a test writes under its tmp_path (JSON reports, ledger lines) validates
    against the published schema."""
    # Asked for before the test, so tmp_path outlives this fixture's check.
    folder = request.getfixturevalue("tmp_path") if "tmp_path" in request.fixturenames else None
    yield
    if folder is None:
        return
    files = [p for p in folder.rglob("*.json*") if p.suffix in (".json", ".jsonl") and p.is_file()]
    records = []
    for path in files:
        if path.stat().st_size > 4_000_000:
            continue
        lines = path.read_text(errors="replace").splitlines() if path.suffix == ".jsonl" else [path.read_text()]
        for line in lines:
            try:
                data = json.loads(line)
            except ValueError:
                continue
            if isinstance(data, dict) and "schema_version" in data and "kind" in data:
                records.append((path, data))
    if records:
        validator = request.getfixturevalue("record_validator")
        for path, data in records:
            errors = sorted(validator.iter_errors(data), key=lambda e: list(e.path))
            assert not errors, f"{path}: {errors[0].message} at {list(errors[0].path)}"
