"""Tune a scene in the browser: ``cumuliform preview [PRESET_OR_FILE]`` (docs/preview.md)."""
