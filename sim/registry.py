"""A lazy, name-based plugin registry, shared by annotators, filters and policies.

Built-in plugins are listed by name and module, not imported: looking one up imports only its module (which
registers itself), so choosing the `privileged` annotator never loads an HTTP client or a vision model. Anyone can
register more plugins, eagerly (an object) or lazily (a module that registers the name when imported).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Generic, TypeVar

T = TypeVar("T")


class Registry(Generic[T]):
    """`name -> plugin` for one kind of plugin (`kind` names it in errors)."""

    def __init__(self, kind: str, modules: Mapping[str, str] | None = None) -> None:
        self.kind = kind
        self._modules: dict[str, str] = dict(modules or {})  # name -> module that registers it when imported
        self._plugins: dict[str, T] = {}

    def register(self, name: str) -> Callable[[T], T]:
        """A decorator that registers its target under `name`."""

        def add(plugin: T) -> T:
            self.add(name, plugin)
            return plugin

        return add

    def add(self, name: str, plugin: T) -> None:
        known = self._plugins.get(name)
        if known is not None and known is not plugin:
            raise ValueError(f"{self.kind} {name!r} registered twice")
        self._plugins[name] = plugin

    def add_module(self, name: str, module: str) -> None:
        """Register `name` lazily: `module` is imported, and must register `name`, on first lookup."""
        self._modules[name] = module

    def names(self) -> tuple[str, ...]:
        return tuple(sorted(set(self._modules) | set(self._plugins)))

    def __contains__(self, name: object) -> bool:
        return name in self._plugins or name in self._modules

    def get(self, name: str) -> T:
        """The plugin registered as `name`; an unknown name is a KeyError listing the known ones."""
        if name not in self._plugins and name in self._modules:
            importlib.import_module(self._modules[name])
            if name not in self._plugins:
                raise RuntimeError(f"module {self._modules[name]} did not register {self.kind} {name!r}")
        try:
            return self._plugins[name]
        except KeyError:
            raise KeyError(f"unknown {self.kind} {name!r} (known: {', '.join(self.names())})") from None
