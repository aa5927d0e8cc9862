"""Helpers of the Waymo adapter not in `drivepose_adapters.common` (`seconds_to_ns` and `prepare_export_dir` have a
twin in `drivepose_adapters.pandaset._util`: candidates for `common`)."""
from __future__ import annotations

from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Any

from drivepose.errors import DriveposeError


def seconds_to_ns(value: Any, where: str) -> int:
    """int64 ns of a time in seconds, exact for the decimal text of the value (a float is read through its
    shortest repr, e.g. 1553640000.207461 -> 1553640000207461000 ns)."""
    try:
        if isinstance(value, bool) or value is None:
            raise TypeError
        d = value if isinstance(value, Decimal) else Decimal(repr(value) if isinstance(value, float) else str(value))
        if not d.is_finite():
            raise ValueError
        return int((d * 1_000_000_000).to_integral_value())
    except (TypeError, ValueError, InvalidOperation):
        raise DriveposeError(f"not a time in seconds: {value!r}", where) from None


def prepare_export_dir(out: Path) -> None:
    """`out` must not exist or be an empty directory (removed here, so that it can be created atomically)."""
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise DriveposeError("export target exists and is not a directory", str(out), "choose another --out")
    if out.is_dir():
        if any(out.iterdir()):
            raise DriveposeError("export target exists and is not empty", str(out), "choose another --out")
        out.rmdir()
