"""Experiment configs: Python files with `get_config()`, one typed schema, one place for data paths.

Code reads config keys directly and never supplies a default of its own: every key is declared
once in `schema.SCHEMA` (type, allowed values), holds its value in the config files
(configs/streammos_v.py has them all), and is checked where a config enters (`load_config`, a
checkpoint's saved config, overrides, the start of training).
"""
from streammos_jax.config.files import (REFERENCE, RENAMED, _import_config, apply_overrides,
                                        config_dir, config_names, config_path, load_config,
                                        missing_keys, override_aliases, reference_config, stage_config,
                                        upgrade_config, validate)
from streammos_jax.config.paths import ENV as SHARED_ENV
from streammos_jax.config.paths import resolve as resolve_path
from streammos_jax.config.paths import resolve_folders
from streammos_jax.config.paths import shared_data, shared_root
from streammos_jax.config.schema import SCHEMA, choices

__all__ = ["REFERENCE", "RENAMED", "SCHEMA", "SHARED_ENV", "apply_overrides", "choices", "config_dir",
           "config_names", "config_path", "load_config", "missing_keys", "override_aliases", "reference_config",
           "resolve_folders", "resolve_path", "shared_data", "shared_root", "stage_config", "upgrade_config", "validate"]
