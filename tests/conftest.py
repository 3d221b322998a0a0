"""Shared fixtures of the test suite (the builders behind them are in ``builders.py``)."""
from __future__ import annotations

import pytest
import torch

from builders import TINY, cartpole_gp, cartpole_trainer, make_trainer, query_env, recipe_cfg, run_recipe, run_until

# One torch thread, as the recipes run by default (threads=1): the library never changes torch's setting.
torch.set_num_threads(1)


@pytest.fixture
def seeded():
    """Seeds torch's global RNG (for tests that build random data)."""
    torch.manual_seed(0)
    yield


# ---------------------------------------------------------------- the builders as fixtures
@pytest.fixture
def recipe_config():
    """``recipe_config(*overrides, recipe="devdagger")``: a composed config of ``recipes/conf`` (plain values)."""
    def make(*overrides: str, recipe: str = "devdagger", tiny: bool = False) -> dict:
        return recipe_cfg(*overrides, recipe=recipe, base=TINY if tiny else ())
    return make


@pytest.fixture
def recipe_run():
    """``recipe_run(cfg, run_dir, resume=False)``: one run of the recipe script; returns its results."""
    return run_recipe


@pytest.fixture
def trainer_factory():
    """``trainer_factory(env, learner, dataset, total_frames=..., ...)``: a DAggerTrainer over an in-process collector."""
    return make_trainer


@pytest.fixture
def cartpole_run():
    """``cartpole_run(run_dir=None, frames=..., gate=None, expert=None, learner=None, ...)``: a seeded in-process
    cart-pole trainer (query env, GP novice, 1000-row dataset), see ``builders.cartpole_trainer``."""
    return cartpole_trainer


@pytest.fixture
def interrupted():
    """``interrupted(trainer, frames)``: the trainer's loop stopped after ``frames`` steps (a killed run)."""
    return run_until


@pytest.fixture
def gp_factory():
    """``gp_factory(capacity=5000, **options)``: the cart-pole state GP novice."""
    return cartpole_gp


@pytest.fixture
def env_factory():
    """``env_factory(gate=None, expert=None, seed=0, max_steps=100, **env_options)``: cart-pole with a query transform."""
    return query_env
