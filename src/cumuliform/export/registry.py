"""Every output a run can write, registered in one place.

The command line's ``--export`` choices and option flags, the manifest's record of the options that change a
file's bytes, and the run's memory estimate all come from ``OUTPUTS``: a new output is one class (derived from
``cumuliform.export.base.Output``, in a module of its own) and one line here.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from cumuliform.export.base import Output, OutputError, OutputOption
from cumuliform.export.images import ExrOutput, PngOutput
from cumuliform.export.particles import NpzOutput, PlyOutput, UsdOutput
from cumuliform.export.vdb import VdbOutput

__all__ = ["ALWAYS", "OUTPUTS", "choose_outputs", "option_flags"]

OUTPUTS: Mapping[str, type[Output]] = {o.name: o for o in (PngOutput, ExrOutput, VdbOutput, PlyOutput, NpzOutput,
                                                           UsdOutput)}
"""Every output, by name. The picture (``png``) is always written; the others are chosen with ``--export``."""

ALWAYS = ("png",)


def choose_outputs(names: Sequence[str], values: Mapping[str, Any] | None = None) -> list[Output]:
    """The outputs called ``names`` (plus the ones always written, and those a chosen one ``needs``: the USD
    stage refers to the OpenVDB files), each with the values of its options found in ``values`` (option name ->
    value; only the outputs that have an option take it)."""
    unknown = [n for n in names if n not in OUTPUTS]
    if unknown:
        choices = ", ".join(n for n in OUTPUTS if n not in ALWAYS)
        raise OutputError(f"unknown export {unknown[0]!r}: expected a comma list of {choices}")
    values = dict(values or {})
    needed = [need for name in names for need in OUTPUTS[name].needs]
    chosen = list(dict.fromkeys([*ALWAYS, *needed, *names]))  # an output after those it needs (their finish first)
    outputs = []
    for name in chosen:
        cls = OUTPUTS[name]
        own = {o.name: values[o.name] for o in cls.options if o.name in values}
        outputs.append(cls(**own))
    for option in {o.name for cls in OUTPUTS.values() for o in cls.options} & set(values):
        owners = [cls.name for cls in OUTPUTS.values() if any(o.name == option for o in cls.options)]
        default = next(o.default for cls in OUTPUTS.values() for o in cls.options if o.name == option)
        if values[option] != default and not set(owners) & set(chosen):
            raise OutputError(f"option {option!r} belongs to the {' or '.join(owners)} export, which is not chosen "
                              f"(add --export {owners[0]})")
    return outputs


def option_flags() -> list[tuple[str, OutputOption]]:
    """(output name, option) of every output's command-line option."""
    return [(cls.name, option) for cls in OUTPUTS.values() for option in cls.options]
