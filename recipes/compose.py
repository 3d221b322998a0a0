"""What the multi-run scripts share: the recipes' config folder, composing a config, and the recipe's ``run``.

``recipes/table1``, ``recipes/state_table.py`` and ``recipes/visual_table.py`` run
``recipes/devdagger/devdagger.py`` many times, each with its own hydra overrides, in-process (the
job runner's workers import this module).
"""
from __future__ import annotations

import importlib.util
import sys
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

__all__ = ["CONF", "RECIPE", "compose", "load_recipe"]

#: The recipes' config folder.
CONF = Path(__file__).resolve().parent / "conf"
#: The recipe script: BC, vanilla DAgger and DevDAgger (``--config-name``).
RECIPE = Path(__file__).resolve().parent / "devdagger" / "devdagger.py"
_MODULE = "torchrl_devdagger_recipe"


def compose(recipe: str, overrides: Sequence[str] = (), conf: str | Path = CONF) -> dict[str, Any]:
    """The config ``recipe`` (``bc``, ``dagger``, ``devdagger``) of ``conf`` with hydra ``overrides``, as plain values."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.hydra_config import HydraConfig
    from hydra.initialize import get_gh_backup, restore_gh_from_backup
    from omegaconf import OmegaConf, open_dict

    from torchrl_devdagger.config.store import register_configs

    register_configs()
    # inside a hydra app (a multi-run script running a job in its own process): compose beside it, then put it back
    backup, outer = get_gh_backup(), HydraConfig.instance().cfg
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(Path(conf).resolve()), version_base=None, job_name=recipe):
            cfg = hydra_compose(config_name=recipe, overrides=list(overrides), return_hydra_config=True)
            HydraConfig.instance().set_config(cfg)  # for the ${hydra:...} interpolations (e.g. logger.exp_name)
            with open_dict(cfg):
                del cfg["hydra"]
            return OmegaConf.to_container(cfg, resolve=True)
    finally:
        restore_gh_from_backup(backup)
        if outer is not None:
            HydraConfig.instance().cfg = outer


def load_recipe() -> ModuleType:
    """The recipe script as a module (its ``run(cfg, run_dir)`` is one run)."""
    module = sys.modules.get(_MODULE)
    if module is None:
        spec = importlib.util.spec_from_file_location(_MODULE, RECIPE)
        module = importlib.util.module_from_spec(spec)
        sys.modules[_MODULE] = module
        spec.loader.exec_module(module)
    return module
