"""Scenarios: the scenario file's sections and keys as attributes, every edit checked.

A :class:`Scenario` holds the scenario in its file form (the sections and keys of a TOML
scenario file, every value explicit, SI units). Reading an attribute gives a section, a list
of sections (``electrodes``, ``particles``, ``walls``, a particle's ``shells``) or a value;
assigning one checks the whole scenario again with the checks of the command line, so a
refused value raises :class:`depsim.ScenarioError` with the command line's key path and
message and leaves the scenario as it was. Edit a copy to keep the original::

    sc = depsim.Scenario.from_toml("scenarios/cage.toml")
    sc2 = sc.copy()
    sc2.field.frequency = 1e6          # Hz
    sc2.particles[0].radius = 5e-5     # m
"""

from __future__ import annotations

import copy as _copy
import os
from collections.abc import Iterator, Mapping
from typing import Any

from . import _depsim

__all__ = ["Scenario"]


def _plain(v: Any) -> Any:
    """A value with NumPy scalars and arrays as Python numbers and lists."""
    if hasattr(v, "tolist") and not isinstance(v, (str, bytes)):
        return v.tolist()
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def _show(value: Any) -> Any:
    """What reading a value gives: a list of numbers as a tuple (assign the whole value to
    change it), other values as they are."""
    if isinstance(value, list) and not any(isinstance(x, (dict, list)) for x in value):
        return tuple(value)
    return value


class _Node:
    """A section or list of sections of a scenario, read and written through its root."""

    __slots__ = ("_root", "_path")

    def __init__(self, root: Scenario, path: tuple[str | int, ...]) -> None:
        object.__setattr__(self, "_root", root)
        object.__setattr__(self, "_path", path)

    def _value(self) -> Any:
        v: Any = self._root._data
        for k in self._path:
            v = v[k]
        return v

    def _wrap(self, key: str | int, value: Any) -> Any:
        path = self._path + (key,)
        if isinstance(value, dict):
            return _Section(self._root, path)
        if isinstance(value, list) and value and all(isinstance(x, dict) for x in value):
            return _List(self._root, path)
        if isinstance(value, list) and not value and key in _SECTION_LISTS:
            return _List(self._root, path)
        return _show(value)

    def __eq__(self, other: object) -> bool:
        if isinstance(other, _Node):
            return self._value() == other._value()
        return self._value() == other


class _Section(_Node):
    """A section (``sc.field``) or one entry of a list (``sc.particles[0]``)."""

    __slots__ = ()

    def __getattr__(self, name: str) -> Any:
        v = self._value()
        if name not in v and name in _SECTION_LISTS:
            return _List(self._root, self._path + (name,))  # a list the file form leaves out while empty
        if name.startswith("_") or name not in v:
            raise AttributeError(
                f"{_name(self._path)} has no key {name!r}; keys: {', '.join(sorted(v))}"
            )
        return self._wrap(name, v[name])

    def __setattr__(self, name: str, value: Any) -> None:
        self._root._set(self._path + (name,), value)

    def __getitem__(self, name: str) -> Any:
        return self.__getattr__(name)

    def __setitem__(self, name: str, value: Any) -> None:
        self._root._set(self._path + (name,), value)

    def __dir__(self) -> list[str]:
        return sorted(self._value())

    def keys(self) -> list[str]:
        """The keys of this section."""
        return list(self._value())

    def to_dict(self) -> dict[str, Any]:
        """A copy of this section as a dict."""
        return _copy.deepcopy(self._value())

    def __repr__(self) -> str:
        return f"<{_name(self._path)} {self._value()!r}>"


class _List(_Node):
    """A list of sections (``sc.particles``): index it, assign an entry, append, delete."""

    __slots__ = ()

    def _value(self) -> Any:
        try:
            return super()._value()
        except KeyError:  # a list the file form leaves out while it is empty
            return []

    def __len__(self) -> int:
        return len(self._value())

    def __getitem__(self, i: int) -> Any:
        v = self._value()
        i = range(len(v))[i]
        return self._wrap(i, v[i])

    def __iter__(self) -> Iterator[Any]:
        return (self[i] for i in range(len(self)))

    def __setitem__(self, i: int, value: Mapping[str, Any]) -> None:
        i = range(len(self._value()))[i]
        self._root._set(self._path + (i,), value)

    def __delitem__(self, i: int) -> None:
        items = list(self._value())
        del items[i]
        self._root._set(self._path, items)

    def append(self, entry: Mapping[str, Any]) -> None:
        """Adds an entry (a dict of the file's keys; the others take their defaults)."""
        self._root._set(self._path, list(self._value()) + [entry])

    def to_list(self) -> list[dict[str, Any]]:
        """A copy of the entries as dicts."""
        return _copy.deepcopy(self._value())

    def __repr__(self) -> str:
        return f"<{_name(self._path)}: {len(self)} entries>"


# Keys whose value is a list of sections, also while empty.
_SECTION_LISTS = {"electrodes", "particles", "walls", "shells"}


def _name(path: tuple[str | int, ...]) -> str:
    out = ""
    for k in path:
        out += f"[{k}]" if isinstance(k, int) else (f".{k}" if out else k)
    return out or "scenario"


class Scenario:
    """A checked depsim scenario (SI units), its sections and keys as attributes.

    Build one with :meth:`from_toml` (a file), :meth:`from_toml_str`, :meth:`from_dict` or
    :meth:`default`; :meth:`to_toml` gives a file that reads back to the same scenario.
    Every assignment (``sc.field.frequency = 1e6``) checks the whole scenario as the command
    line checks a file and raises :class:`depsim.ScenarioError` (key path and message) on a
    refused value, leaving the scenario unchanged. Lists of numbers read as tuples: assign
    the whole value (``sc.particles[0].center = (x, y, z)``).
    """

    __slots__ = ("_data",)

    def __init__(self, data: Mapping[str, Any]) -> None:
        object.__setattr__(self, "_data", _depsim.scenario_check(_plain(data)))

    @classmethod
    def from_toml(cls, path: str | os.PathLike[str]) -> Scenario:
        """Reads and checks a scenario file (TOML)."""
        with open(path, encoding="utf-8") as f:
            return cls.from_toml_str(f.read())

    @classmethod
    def from_toml_str(cls, text: str) -> Scenario:
        """Parses and checks a scenario given as TOML text."""
        sc = cls.__new__(cls)
        object.__setattr__(sc, "_data", _depsim.scenario_from_toml(text))
        return sc

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Scenario:
        """Checks a scenario given as a dict of the file's sections and keys (nested dicts
        and lists; missing keys take the file's defaults)."""
        return cls(d)

    @classmethod
    def default(cls, which: str = "run") -> Scenario:
        """The command line's embedded default: ``"run"`` (the DEP cage, one particle, the
        coarse mesh of ``depsim run``) or ``"field"`` (the cage of the paper's figure 8)."""
        return cls.from_toml_str(_depsim.default_scenario_toml(which))

    def to_toml(self) -> str:
        """The scenario as a TOML file (every value explicit) that reads back to it."""
        return _depsim.scenario_to_toml(self._data)

    def to_dict(self) -> dict[str, Any]:
        """A copy of the scenario as a dict of the file's sections and keys."""
        return _copy.deepcopy(self._data)

    def copy(self) -> Scenario:
        """An independent copy (edits to it leave this scenario alone)."""
        sc = Scenario.__new__(Scenario)
        object.__setattr__(sc, "_data", _copy.deepcopy(self._data))
        return sc

    __copy__ = copy

    def __deepcopy__(self, memo: dict[int, Any]) -> Scenario:
        return self.copy()

    def warnings(self) -> list[str]:
        """What the scenario allows but probably does not mean (the command line's warnings)."""
        return _depsim.scenario_warnings(self._data)

    def _set(self, path: tuple[str | int, ...], value: Any) -> None:
        data = _copy.deepcopy(self._data)
        target: Any = data
        for k in path[:-1]:
            target = target[k]
        target[path[-1]] = _plain(value)
        object.__setattr__(self, "_data", _depsim.scenario_check(data))

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        data = self._data
        if name in data:
            return _Section(self, ())._wrap(name, data[name])
        if name in _SECTION_LISTS:
            return _List(self, (name,))
        raise AttributeError(f"a scenario has no key {name!r}; keys: {', '.join(sorted(data))}")

    def __setattr__(self, name: str, value: Any) -> None:
        self._set((name,), value)

    def __dir__(self) -> list[str]:
        return sorted(set(self._data) | {"copy", "to_dict", "to_toml", "warnings"})

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Scenario) and self._data == other._data

    def __repr__(self) -> str:
        d = self._data
        cells = d.get("domain", {}).get("cells")
        return (
            f"<depsim.Scenario {d.get('title', '')!r}: cells {cells}, "
            f"{len(d.get('particles', []))} particles, {len(d.get('electrodes', []))} electrodes>"
        )


def as_scenario(s: Scenario | Mapping[str, Any] | str | os.PathLike[str]) -> Scenario:
    """A :class:`Scenario` from a scenario, a dict or the path of a TOML file."""
    if isinstance(s, Scenario):
        return s
    if isinstance(s, Mapping):
        return Scenario.from_dict(s)
    return Scenario.from_toml(s)
