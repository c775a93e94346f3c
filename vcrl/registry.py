"""What the registries of vcrl's continual learners share: a part that is one file, registered with a decorator and
checked when its class is defined, whose options are a frozen dataclass of fields made with ``option``.

Two registries use it: the continual-RL methods of ``vcrl ppo --sequence`` (``vcrl.methods``) and the SRL learners
of ``vcrl encode`` (``vcrl.learners``). From a registry come the command line's choices, one option ``--NAME-OPTION``
per option of each part (its default and source in its help), the options a manifest or checkpoint records, and
the checks of values given in a sweep file or on the command line. Torch-free, so that the command line reads it
without torch.
"""

from __future__ import annotations

import dataclasses
import importlib
import pkgutil
from pathlib import Path

from vcrl.checkpoints import RunError


def option(
    default,
    help: str,
    source: str,
    *,
    minimum: float | None = None,
    above: float | None = None,
    maximum: float | None = None,
    below: float | None = None,
    recorded_as: str | None = None,
):
    """One field of a part's ``Options``: its ``default``, a line of ``help``, the ``source`` of the default, its
    bounds (``minimum`` and ``maximum`` allowed, ``above`` and ``below`` not) and, for records written before the
    part had ``options``, the flat key it was recorded under (default ``NAME_OPTION``). A trailing underscore of
    the field's name (``lambda_``) is not part of its flag."""
    meta = {
        "help": help,
        "source": source,
        "low": above if above is not None else minimum,
        "low_open": above is not None,
        "high": below if below is not None else maximum,
        "high_open": below is not None,
        "recorded_as": recorded_as,
    }
    return dataclasses.field(default=default, metadata=meta)


@dataclasses.dataclass(frozen=True)
class NoOptions:
    """The options of a part that has none."""


class Registry:
    """The parts of one kind (``kind``: "method"), chosen with ``flag`` (``--method``), each a module of ``package``
    deriving from ``base``; listed in ``order``, then the others alphabetically."""

    def __init__(self, kind: str, flag: str, package: str, folder: Path, base: type, order: tuple[str, ...]):
        self.kind, self.flag, self.package, self.folder, self.base, self.order = (
            kind,
            flag,
            package,
            folder,
            base,
            order,
        )
        self._parts: dict[str, type] = {}
        self._loaded = False

    def register(self, cls: type) -> type:
        """Class decorator: add a part to the registry, checking what it declares."""
        kind = self.kind
        if not (isinstance(cls, type) and issubclass(cls, self.base)):
            raise TypeError(f"{cls!r} is not a {self.base.__module__}.{self.base.__name__}: a {kind} derives from it")
        name = getattr(cls, "name", None)
        if not isinstance(name, str) or not name.replace("-", "_").isidentifier() or name != name.lower():
            raise TypeError(f"{kind} class {cls.__name__}'s name must be a lower-case identifier, got {name!r}")
        if not isinstance(getattr(cls, "summary", None), str) or not cls.summary:
            raise TypeError(f"{kind} class {cls.__name__} lacks a summary (one line: what protects the earlier tasks)")
        options = cls.Options
        if not (dataclasses.is_dataclass(options) and options.__dataclass_params__.frozen):
            raise TypeError(f"{kind} {name!r}'s Options must be a frozen dataclass")
        for f in dataclasses.fields(options):
            if not {"help", "source"} <= set(f.metadata) or not f.metadata["source"]:
                raise TypeError(f"{kind} {name!r}'s option {f.name!r} must be made with vcrl.registry.option")
            if f.default is dataclasses.MISSING or type(f.default) not in (int, float, bool):
                raise TypeError(f"{kind} {name!r}'s option {f.name!r} needs a number or a bool as default")
            problem = _out_of_bounds(f, f.default)
            if problem:
                raise TypeError(f"{kind} {name!r}'s option {f.name!r}: its default {problem}")
        other = self._parts.get(name)
        if other is not None and other.__qualname__ != cls.__qualname__:
            raise TypeError(
                f"two {kind}s are named {name!r}: {other.__module__}.{other.__qualname__} and "
                f"{cls.__module__}.{cls.__qualname__}"
            )
        self._parts[name] = cls
        return cls

    def _load(self) -> None:
        """Import every module of the package, so that every file has registered its part."""
        if self._loaded:
            return
        self._loaded = True
        for module in pkgutil.iter_modules([str(self.folder)]):
            if not module.name.startswith("_"):
                importlib.import_module(f"{self.package}.{module.name}")

    def names(self) -> list[str]:
        """Every registered part, in ``order``, then the others alphabetically."""
        self._load()
        return [m for m in self.order if m in self._parts] + sorted(m for m in self._parts if m not in self.order)

    def order_key(self, name: str) -> tuple:
        """Sort key that lists parts as ``names`` does (unknown names last)."""
        names = self.names()
        return (names.index(name) if name in names else len(names), name)

    def get(self, name: str) -> type:
        """The registered part ``name``; RunError naming the choices if there is none."""
        self._load()
        if name not in self._parts:
            raise RunError(f"unknown {self.flag} {name!r}: choose one of {', '.join(self.names())}")
        return self._parts[name]

    def option_fields(self, name: str) -> list[dataclasses.Field]:
        return list(dataclasses.fields(self.get(name).Options))

    def default_options(self, name: str) -> dict:
        """Part ``name``'s options at their defaults: ``{option: value}``."""
        return {f.name: f.default for f in self.option_fields(name)}

    def parse_options(self, name: str, given: dict, where: str | None = None) -> dict:
        """Part ``name``'s options: its defaults with ``given`` over them, each checked (RunError naming ``where``,
        by default the registry's flag, and the option otherwise)."""
        where = where or self.flag
        if not isinstance(given, dict):
            raise RunError(f"{where} {name}'s options must map option names to values, got {given!r}")
        fields = {f.name: f for f in self.option_fields(name)}
        unknown = sorted(set(given) - set(fields))
        if unknown:
            raise RunError(f"{where} {name} has no option {unknown[0]!r} (its options: {', '.join(fields) or 'none'})")
        out = self.default_options(name)
        for key, value in given.items():
            f, shown = fields[key], key.rstrip("_")
            kind = type(f.default)
            if isinstance(value, bool) != (kind is bool) or not isinstance(value, (int, float)):
                raise RunError(f"{where} {name}'s option {shown} must be a {kind.__name__}, got {value!r}")
            if kind is int and value != int(value):
                raise RunError(f"{where} {name}'s option {shown} must be a whole number, got {value!r}")
            problem = _out_of_bounds(f, value)
            if problem:
                raise RunError(f"{where} {name}'s option {shown} {problem}")
            out[key] = kind(value)
        return out

    def recorded_options(self, name: str, record: dict) -> dict:
        """The options ``record`` (a manifest's config, a checkpoint's hyperparameters) holds for part ``name``: its
        ``options``, or for a record written before the part had them, the flat keys each option was recorded under
        (an option added since at its default, which is what the part did before it had the option)."""
        if record.get("options") is not None:
            return dict(record["options"])
        return {
            f.name: record.get(f.metadata.get("recorded_as") or f"{name}_{f.name.rstrip('_')}", f.default)
            for f in self.option_fields(name)
        }

    def option_flag(self, name: str, f: dataclasses.Field) -> str:
        """``--NAME-OPTION``: the command-line option of part ``name``'s option ``f``."""
        return f"--{name}-{f.name.rstrip('_')}".replace("_", "-")

    def _flag_owners(self) -> dict[str, tuple[str, dataclasses.Field]]:
        """``{NAME_OPTION: (part, field)}`` over every part's options: the generated flags' parameter names."""
        return {
            f"{name}_{f.name}".replace("-", "_"): (name, f) for name in self.names() for f in self.option_fields(name)
        }

    def click_options(self) -> list:
        """One ``click.option`` per option of every part (``--l2-coef``, ...), each with its default and source in its
        help; its value is None where not given, so that an option of a part not chosen can be refused."""
        import click

        out = []
        for dest, (name, f) in self._flag_owners().items():
            meta = f.metadata
            if type(f.default) is bool:
                kind = click.BOOL
            else:
                ranged = click.IntRange if type(f.default) is int else click.FloatRange
                kind = ranged(meta["low"], meta["high"], min_open=meta["low_open"], max_open=meta["high_open"])
            help_text = f"{self.flag} {name}: {f.metadata['help']} Default {f.default:g} ({f.metadata['source']})."
            out.append(click.option(self.option_flag(name, f), dest, type=kind, default=None, help=help_text))
        return out

    def options_from_flags(self, chosen: list[str], values: dict) -> dict[str, dict]:
        """``{part: options}`` of the ``chosen`` parts from the generated flags' ``values`` (``{NAME_OPTION: value or
        None}``); RunError where an option of a part not chosen was given."""
        owners = self._flag_owners()
        given: dict[str, dict] = {name: {} for name in chosen}
        for key, value in values.items():
            if value is None:
                continue
            name, f = owners[key]
            if name not in given:
                choice = " or ".join(f"{self.flag} {c}" for c in chosen)
                raise RunError(f"{self.option_flag(name, f)} is an option of {self.flag} {name}, not of {choice}")
            given[name][f.name] = value
        return {name: self.parse_options(name, options) for name, options in given.items()}


def _out_of_bounds(f: dataclasses.Field, value) -> str | None:
    low, high, low_open, high_open = (f.metadata.get(k) for k in ("low", "high", "low_open", "high_open"))
    if low is not None and (value <= low if low_open else value < low):
        return f"must be {'above' if low_open else 'at least'} {low:g}, got {value!r}"
    if high is not None and (value >= high if high_open else value > high):
        return f"must be {'below' if high_open else 'at most'} {high:g}, got {value!r}"
    return None
