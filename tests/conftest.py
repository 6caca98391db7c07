import pytest

import viewimag  # noqa: F401  (chooses the GL backend before mujoco is imported)
from viewimag.envs.tasks import EnvConfig, ViewEnv


@pytest.fixture(scope="session")
def lift_env():
    env = ViewEnv(EnvConfig(task="Lift", views="front"))
    env.reset(seed=0)
    yield env
    env.close()


@pytest.fixture(scope="session")
def door_env():
    env = ViewEnv(EnvConfig(task="Door", views="front"))
    env.reset(seed=0)
    yield env
    env.close()
