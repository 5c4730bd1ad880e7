"""Machine-readable results: the `--json PATH` writer every command shares (contracts section 8)."""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any


def _json_default(o: Any):
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _finite(o: Any):
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o


def to_json_text(obj: Any) -> str:
    """JSON text with numpy types converted and NaN/inf written as null."""
    return json.dumps(_finite(json.loads(json.dumps(obj, default=_json_default, allow_nan=True))),
                      indent=2, allow_nan=False)


def write_json(args: argparse.Namespace, obj: Any) -> None:
    """Write a command's result object to `--json PATH` if given."""
    path = getattr(args, "json", None)
    if path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(to_json_text(obj) + "\n", encoding="utf-8")
        print(f"wrote {p}")
