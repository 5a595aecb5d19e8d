"""Fusion filters: every module of this package registers its algorithm on import."""

import importlib
import pkgutil

from .base import REGISTRY, Filter, ParamError, Params, register

for _module in pkgutil.iter_modules(__path__):
    importlib.import_module(f"{__name__}.{_module.name}")


def names() -> list[str]:
    """The registered algorithm names, sorted."""
    return sorted(REGISTRY)


def get(name: str) -> type[Filter]:
    """The filter class registered under name; ValueError listing the valid names otherwise."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; available: {', '.join(names())}") from None


def create(name: str, assignments: list[str] = ()) -> Filter:
    """A new filter of the named algorithm with parameters from 'name=value' strings."""
    cls = get(name)
    return cls(cls.Params.from_strings(assignments))


__all__ = ["REGISTRY", "Filter", "ParamError", "Params", "create", "get", "names", "register"]
