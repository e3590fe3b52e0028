"""Number types for what comes from outside (REST bodies, plan files, command arguments): finite, and never coerced.

pydantic's default turns `true` into 1.0 and `"1100"` into 1100.0, and lets 1e308 or NaN through a field without
bounds; a plan or a laser target built from such a value is an accident waiting for its scan. These types take an
int or a float, and nothing else, and only a finite one.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

FiniteNumber = Annotated[float, Field(strict=True, allow_inf_nan=False)]
"""A finite int or float (a bool, a string or NaN/infinity is a validation error naming the field)."""
