"""JSON-ready values: what json.dumps(allow_nan=False) accepts, with the values kept."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from twin.adapters.jsonable import jsonable


@dataclass
class Part:
    name: str
    gain: np.ndarray


def test_numpy_dataclasses_and_non_finite_values():
    value = {
        1: (np.float32(0.5), np.int64(3), math.nan, -math.inf),
        "part": Part("k", np.array([1.0, np.nan])),
        "ok": [True, None, "x"],
    }
    out = jsonable(value)
    assert out == {
        "1": [0.5, 3, None, None],
        "part": {"name": "k", "gain": [1.0, None]},
        "ok": [True, None, "x"],
    }
    json.dumps(out, allow_nan=False)  # raises if a NaN or a numpy type slipped through
