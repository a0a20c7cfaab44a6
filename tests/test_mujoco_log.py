"""MuJoCo's warnings reach the `evagate.mujoco` logger, never a MUJOCO_LOG.TXT in the directory a
gate runs from; a handler the process installed itself is left alone."""

from __future__ import annotations

import logging
from types import SimpleNamespace

import pytest

mujoco = pytest.importorskip("mujoco")

from evagate.envs import brax_env  # noqa: E402
from evagate.envs.gymnasium_env import GymnasiumEnv  # noqa: E402
from evagate.envs.mujoco_log import log_mujoco_warning, route_mujoco_warnings  # noqa: E402

# A model MuJoCo 4 compiles with a deprecation warning, as it does Brax's and gymnasium's HalfCheetah.
WARNING_MODEL = (
    '<mujoco><compiler settotalmass="1"/><worldbody><body><freejoint/><geom size=".1"/></body></worldbody></mujoco>'
)
LOG_FILE = "MUJOCO_LOG.TXT"


@pytest.fixture
def bare_mujoco(tmp_path, monkeypatch):
    """A working directory of its own and no MuJoCo warning handler; the process's handler is
    put back afterwards."""
    monkeypatch.chdir(tmp_path)
    before = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(None)
    yield tmp_path
    mujoco.set_mju_user_warning(before)


def test_mujoco_writes_its_log_file_without_a_handler(bare_mujoco):
    """The behaviour routed away: MuJoCo's own handler appends to the working directory's file."""
    mujoco.MjModel.from_xml_string(WARNING_MODEL)
    assert "settotalmass" in (bare_mujoco / LOG_FILE).read_text()


def test_routed_warnings_are_log_records_and_no_file_is_written(bare_mujoco, caplog):
    route_mujoco_warnings()
    with caplog.at_level(logging.WARNING, logger="evagate.mujoco"):
        mujoco.MjModel.from_xml_string(WARNING_MODEL)
    assert not (bare_mujoco / LOG_FILE).exists()
    assert [r.name for r in caplog.records] == ["evagate.mujoco"]
    assert caplog.records[0].getMessage().startswith("MuJoCo: compiler attribute 'settotalmass' is deprecated")


def test_a_handler_the_process_installed_is_kept(bare_mujoco, caplog):
    received = []
    mujoco.set_mju_user_warning(received.append)
    route_mujoco_warnings()
    with caplog.at_level(logging.WARNING, logger="evagate.mujoco"):
        mujoco.MjModel.from_xml_string(WARNING_MODEL)
    assert len(received) == 1 and "settotalmass" in received[0]
    assert not caplog.records and not (bare_mujoco / LOG_FILE).exists()


def test_gymnasium_mujoco_environments_route_before_their_model_compiles(bare_mujoco):
    GymnasiumEnv("gymnasium:HalfCheetah-v5").make()  # its model sets settotalmass
    assert mujoco.get_mju_user_warning() is log_mujoco_warning
    assert not (bare_mujoco / LOG_FILE).exists()


def test_gymnasium_environments_without_mujoco_leave_its_handler_alone(bare_mujoco):
    GymnasiumEnv("gymnasium:CartPole-v1").make()
    assert mujoco.get_mju_user_warning() is None


def test_brax_environments_route_before_their_model_compiles(bare_mujoco, monkeypatch):
    """Brax compiles its model in `get_environment`; a stand-in that compiles the warning model
    there shows the handler is in place by then."""

    def get_environment(name, backend):
        mujoco.MjModel.from_xml_string(WARNING_MODEL)
        return SimpleNamespace(observation_size=3)

    monkeypatch.setattr(brax_env, "import_brax_envs", lambda: SimpleNamespace(get_environment=get_environment))
    assert brax_env._brax_environment.__wrapped__("brax:halfcheetah")[1] == 3  # uncached: the real one stays
    assert not (bare_mujoco / LOG_FILE).exists()
