"""The preview's controls: which scene keys the page shows, each described by its declaration.

A control names a declared key (``[table] key``); everything the page needs comes from
``cumuliform.declare.keys_of``: the widget (slider for a bounded number, list of sliders for an array, menu for a
choice, box for a bool, text for a pair or string), the range, the unit and the tooltip. The control adds only what
a declaration cannot know: a narrower range for the slider where the key allows far more than an artist tunes
(seeds up to any integer, exposure up to 1000), and whether that slider is logarithmic. The number box next to a
slider still takes the key's whole range, and the scene loader checks whatever is typed.

A new key appears in the page by adding one ``Control`` to ``CONTROLS``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from cumuliform.declare import Key, keys_of
from cumuliform.scene.schema import table_classes

__all__ = ["CONTROLS", "Control", "control_specs"]


@dataclass(frozen=True)
class Control:
    """One key of the scene on the page, with the slider's range where the key's own is too wide to slide."""

    table: str
    key: str
    soft_low: float | None = None
    soft_high: float | None = None
    log: bool = False
    """A logarithmic slider (for a key tuned over decades, such as vapour particles per cell)."""

    @property
    def declared(self) -> Key:
        """The key's declaration (KeyError naming the control when the table or key does not exist)."""
        classes = table_classes()
        if self.table not in classes or self.key not in keys_of(classes[self.table]):
            raise KeyError(f"preview control [{self.table}] {self.key}: no such scene key")
        return keys_of(classes[self.table])[self.key]

    def spec(self) -> dict[str, Any]:
        """What the page builds the widget from (JSON-ready)."""
        k = self.declared
        low = self.soft_low if self.soft_low is not None else k.low
        high = self.soft_high if self.soft_high is not None else k.high
        numeric = k.item_kind in ("int", "float") and k.kind != "pair"
        slider = numeric and low is not None and high is not None and math.isfinite(low) and math.isfinite(high)
        return {
            "id": f"{self.table}.{self.key}", "table": self.table, "key": self.key, "kind": k.kind,
            "item": k.item_kind, "doc": k.doc, "unit": k.unit, "allowed": k.allowed(),
            "choices": list(k.choices), "nullable": k.nullable,
            "min": k.low, "max": k.high, "slider": [low, high] if slider else None, "log": self.log and slider,
            "step": 1 if k.item_kind == "int" else None,
        }


CONTROLS: tuple[Control, ...] = (
    Control("scene", "steps", 50, 1000),
    Control("scene", "seed", 0, 999),
    Control("map", "kind"),
    Control("map", "resolution"),
    Control("map", "beta"),
    Control("map", "seed", 0, 999),
    Control("map", "sigma", None, 1.0),
    Control("map", "noise_amplitude"),
    Control("atmosphere", "Wp_max", 0.001, 20.0, log=True),
    Control("mapping", "max_level", None, 8),
    Control("mapping", "selection_ratio"),
    Control("mapping", "first_window_steps", None, 300),
    Control("mapping", "level_delay_steps", None, 200),
    Control("mapping", "window_steps", None, 200),
    Control("mapping", "size_scale", 0.1, 5.0),
    Control("mapping", "species"),
    Control("mapping", "species_thresholds"),
    Control("mapping", "lifetime_s", None, 3600.0),
    Control("wind", "speed_m_s", None, 30.0),
    Control("wind", "direction_deg", 0.0, 360.0),
    Control("wind", "shear_per_km", -10.0, 10.0),
    Control("render", "sun_elevation_deg"),
    Control("render", "sun_azimuth_deg", 0.0, 360.0),
    Control("render", "exposure", 0.1, 10.0, log=True),
    Control("sky", "model"),
    Control("sky", "aerosol_optical_depth", 0.0, 1.0),
    Control("camera", "view"),
    Control("render", "vapour"),
    Control("render", "shading"),
)
"""The keys the page shows, in page order (grouped by table there)."""


def control_specs(controls: tuple[Control, ...] = CONTROLS) -> list[dict[str, Any]]:
    return [control.spec() for control in controls]
