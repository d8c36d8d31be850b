"""What changed between two configs, as ``{"section.field": (old, new)}``, for the tuning log."""

from __future__ import annotations

from typing import Any


def fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def config_diff(old: Any, new: Any) -> dict[str, tuple[Any, Any]]:
    """``{"section.field": (old, new)}`` for every field that differs."""
    if old is None or new is None or not hasattr(new, "to_dict"):
        return {}
    a, b = old.to_dict(), new.to_dict()
    out = {}
    for sec, fields in b.items():
        for k, v in fields.items():
            o = a.get(sec, {}).get(k)
            if o != v:
                out[f"{sec}.{k}"] = (o, v)
    return out


def normalize_changed(changed: dict[str, Any] | None) -> dict[str, tuple[Any, Any]]:
    """Accept ``{"sec.name": new}``, ``{"sec.name": (old, new)}`` or ``{"sec": {"name": new}}``."""
    out: dict[str, tuple[Any, Any]] = {}
    for k, v in (changed or {}).items():
        if isinstance(v, dict):
            for k2, v2 in v.items():
                out[f"{k}.{k2}"] = tuple(v2) if isinstance(v2, (tuple, list)) and len(v2) == 2 else (None, v2)
        else:
            out[str(k)] = tuple(v) if isinstance(v, (tuple, list)) and len(v) == 2 else (None, v)
    return out

