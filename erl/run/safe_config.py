"""A run's recorded config (a checkpoint's ``config``, a run's ``config.yaml``) read back as data.

``hydra.utils.instantiate`` calls whatever a ``_target_`` names, anywhere in a tree, with the
node's other keys as arguments (``_args_`` positionally, ``_partial_`` deferred). A checkpoint
made by someone else is plain data that ``torch.load(weights_only=True)`` lets through, so its
config must never reach ``instantiate`` as written: ``{_target_: numpy.load, allow_pickle: true,
file: ...}`` would run a pickle. :func:`recorded_config` turns the recorded dict into the typed
config ``erl.train`` composes, where

- every ``_target_`` stands in a node whose schema (:mod:`erl.run.config`) declares exactly that
  target (``mp`` and ``task`` choose their schema by it, among those the schemas declare);
- no other Hydra key (``_args_``, ``_partial_``, ``_recursive_``, ``_convert_``) and no
  interpolation (``${...}``: a recorded config is resolved) appears;
- every key is one its schema declares, every key its schema declares is there, and every value is
  in range (:func:`erl.run.config.validate`).

Anything else raises :class:`UnsafeConfigError` naming the file and the key, before any import
of what the config names, and, where the erl that wrote the config is known (a checkpoint's
version record), naming it beside the one reading it. erl reads only what today's schemas declare
(no renamed targets, no keys filled in for an older config), so such a run is redone with the
version that made it (:mod:`erl.run.provenance`), or started over.
"""

from __future__ import annotations

from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

__all__ = ["UnsafeConfigError", "recorded_config", "schema_config", "check_targets"]

#: Hydra's instantiate keys other than _target_: each changes how (or whether) a target is called
_HYDRA_KEYS = ("_args_", "_partial_", "_recursive_", "_convert_")


class UnsafeConfigError(ValueError):
    """A recorded config that erl will not build from; the message names the file and the key."""


def _group_schemas(group: str) -> list[type]:
    """The schema classes registered under ``schema/<group>`` (:func:`erl.run.config.register_configs`)."""
    from hydra.core.config_store import ConfigStore

    import erl.run.config  # noqa: F401  (registers them)

    nodes = ConfigStore.instance().repo["schema"][group]
    return [OmegaConf.get_type(entry.node) for entry in nodes.values()]


def _schemas() -> dict[str, dict[str, type]]:
    """``{config path: {target: schema}}`` of the nodes whose schema the recorded ``_target_`` picks."""
    return {path: {_declared_target(s): s for s in _group_schemas(path)} for path in ("mp", "task")}


def _algo_schemas() -> dict[str, type]:
    """``{algo.name: schema}``."""
    return {next(f.default for f in fields(s) if f.name == "name"): s for s in _group_schemas("algo")}


def _declared_target(schema: type | None) -> str | None:
    if schema is None or not is_dataclass(schema):
        return None
    for f in fields(schema):
        if f.name == "_target_":
            return f.default
    return None


def _fail(source: str, key: str, why: str) -> UnsafeConfigError:
    return UnsafeConfigError(f"{source}: config key {key!r} {why}; erl builds a recorded config only from what its "
                             "own schemas (erl/run/config.py) declare, so nothing was built from this file")


def _check_plain(value: Any, source: str, key: str) -> None:
    """Plain data only; no Hydra keys, no interpolations."""
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str):
                raise _fail(source, f"{key}[{k!r}]", "is not a string key")
            name = f"{key}.{k}" if key else k
            if k in _HYDRA_KEYS:
                raise _fail(source, name, "is one of Hydra's instantiate keys, which change how a target is called")
            _check_plain(v, source, name)
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            if isinstance(v, dict) and "_target_" in v:
                raise _fail(source, f"{key}[{i}]._target_", "stands in a list, where no schema declares a target")
            _check_plain(v, source, f"{key}[{i}]")
    elif isinstance(value, str):
        if "${" in value:
            raise _fail(source, key, f"holds an interpolation ({value!r}); a recorded config is resolved")
    elif not (value is None or isinstance(value, (bool, int, float))):
        raise _fail(source, key, f"holds a {type(value).__name__}, not plain data")


def _typed(node: Any, schema: type, source: str, key: str) -> DictConfig:
    """``node`` merged into ``schema`` (unknown keys and wrong types refused, naming the key)."""
    from omegaconf.errors import OmegaConfBaseException

    if not isinstance(node, dict):
        raise _fail(source, key, f"must be a mapping, got {type(node).__name__}")
    try:
        return OmegaConf.merge(OmegaConf.structured(schema), node)
    except OmegaConfBaseException as err:
        where = f"{key}.{err.full_key}" if getattr(err, "full_key", None) else key
        raise _fail(source, where, f"does not fit {schema.__name__} ({' '.join(str(err).split()[:40])})") from None


def recorded_config(config: Any, source: str | Path, written_by: dict[str, Any] | None = None) -> DictConfig:
    """``config`` (a run's recorded, resolved config as plain data) as the typed config ``erl.train``
    composes, checked as the module docstring says; ``source`` names the file in errors and
    ``written_by`` (the :func:`erl.run.provenance.provenance` record of the erl that wrote it, where
    the caller has it) the version an error names beside today's."""
    try:
        cfg = schema_config(config, source)
        _check_complete(config, cfg, str(source))
    except UnsafeConfigError as err:
        if written_by is None:
            raise
        from erl.run.provenance import describe, provenance

        raise UnsafeConfigError(f"{err}. The config was written by {describe(written_by)}; this is "
                                f"{describe(provenance())}: rerun it with the erl that wrote it, or start it "
                                "over with today's") from None
    return cfg


def schema_config(config: Any, source: str | Path) -> DictConfig:
    """``config`` merged into today's schemas (checked as :func:`recorded_config` checks it), where a
    key the config lacks takes its schema's default: how a partial config (a test's, a hand-written
    one) is completed. :func:`recorded_config` refuses a recorded config that lacks a key."""
    import erl.run.config as ec

    source = str(source)
    if not isinstance(config, dict):
        raise UnsafeConfigError(f"{source}: the recorded config must be a mapping, got {type(config).__name__}")
    _check_plain(config, source, "")
    if "_target_" in config:
        raise _fail(source, "_target_", "stands at the top level, where no schema declares a target")
    data = dict(config)
    typed: dict[str, Any] = {}
    for path, table in _schemas().items():
        node = data.pop(path, None)
        if node is None:
            raise _fail(source, path, "is missing")
        target = node.get("_target_") if isinstance(node, dict) else None
        if target not in table:
            raise _fail(source, f"{path}._target_", f"is {target!r}; allowed: {sorted(table)}")
        typed[path] = _typed(node, table[target], source, path)
    algo = data.pop("algo", None)
    name = algo.get("name") if isinstance(algo, dict) else None
    if name not in _algo_schemas():
        raise _fail(source, "algo.name", f"is {name!r}; allowed: {sorted(_algo_schemas())}")
    typed["algo"] = _typed(algo, _algo_schemas()[name], source, "algo")
    base = OmegaConf.structured(ec.Config)
    try:
        cfg = OmegaConf.merge(base, data)
    except Exception as err:  # omegaconf's errors name the key but not the file
        raise _fail(source, getattr(err, "full_key", "") or "?", f"does not fit the config schema ({err})") from None
    for path, node in typed.items():
        cfg[path] = node
    check_targets(cfg, source)
    try:
        ec.validate(cfg)
    except (KeyError, ValueError) as err:
        raise UnsafeConfigError(f"{source}: {err.args[0] if err.args else err}") from None
    return cfg


def _leaf_keys(value: Any, prefix: str = "") -> set[str]:
    """Dotted keys of the leaves of nested dicts (an empty dict is a leaf)."""
    if not isinstance(value, dict) or not value:
        return {prefix} if prefix else set()
    return set().union(*(_leaf_keys(v, f"{prefix}.{k}" if prefix else str(k)) for k, v in value.items()))


def _check_complete(config: dict, cfg: DictConfig, source: str) -> None:
    """Refuse a recorded config that lacks a key its schema declares: erl records every key, so a
    missing one means another version wrote it, with a default that may not be today's."""
    declared = _leaf_keys(OmegaConf.to_container(cfg, enum_to_str=True))
    recorded = _leaf_keys(config)
    missing = sorted(k for k in declared - recorded if not any(r.startswith(k + ".") for r in recorded))
    if missing:
        more = f" (and {len(missing) - 1} more: {', '.join(missing[1:6])}{', ...' if len(missing) > 6 else ''})" \
            if len(missing) > 1 else ""
        raise _fail(source, missing[0], f"is missing{more}, though today's schema declares it")


def check_targets(cfg: DictConfig, source: str | Path) -> None:
    """Raise :class:`UnsafeConfigError` unless every ``_target_`` in ``cfg`` is the one its node's
    schema declares (a node without a schema may name none)."""
    _walk_targets(cfg, str(source), "")


def _walk_targets(node: Any, source: str, key: str) -> None:
    if isinstance(node, DictConfig):
        if node._is_none() or node._is_missing():
            return
        schema = OmegaConf.get_type(node)
        if "_target_" in node:
            declared = _declared_target(schema)
            if declared is None or node["_target_"] != declared:
                where = f"{key}._target_" if key else "_target_"
                raise _fail(source, where, f"is {node['_target_']!r}; its node's schema declares {declared!r}")
        for k in node.keys():
            if k in _HYDRA_KEYS:
                raise _fail(source, f"{key}.{k}" if key else str(k), "is one of Hydra's instantiate keys")
            _walk_targets(node._get_node(k), source, f"{key}.{k}" if key else str(k))
    elif isinstance(node, ListConfig):
        if node._is_none() or node._is_missing():
            return
        for i in range(len(node)):
            _walk_targets(node._get_node(i), source, f"{key}[{i}]")
