"""Records and outputs pickle as their field values and come back equal."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest

from twin import messages
from twin.frames import Setpoint
from twin.stream import outputs

RECORDS = [
    messages.Heartbeat(1, 2, 12, 129, 4, 4),
    messages.SystemTime(5, 1_700_000_000_000_000_000),
    messages.Attitude(7, (0.1, -0.2, 3.0), (0.01, 0.02, float("nan"))),
    messages.AttitudeQuaternion(8, (1.0, 0.0, 0.0, 0.0), (0.0, 0.1, 0.2)),
    messages.LocalPositionNed(9, (1.0, 2.0, 3.0), (0.1, 0.2, 0.3)),
    messages.PositionTarget(10, (5.0, -5.0, -2.5), 0.75),
    messages.TruthState(11, tuple(float(i) for i in range(12))),
    messages.ClockReset(12, 99),
]


def _values(obj):
    return [
        np.asarray(v).tolist() if isinstance(v, np.ndarray) else repr(v)
        for v in (getattr(obj, f.name) for f in dataclasses.fields(obj))
    ]


@pytest.mark.parametrize("record", RECORDS, ids=lambda r: type(r).__name__)
def test_records_round_trip_through_pickle(record):
    back = pickle.loads(pickle.dumps(record))
    assert type(back) is type(record) and _values(back) == _values(record)


def test_outputs_round_trip_through_pickle():
    x = np.linspace(-1, 1, 12)
    items = [
        outputs.Estimate(5, x, np.eye(12), 1.5, 6, "ATTITUDE", False, True),
        outputs.Forecast(
            5, 2.5, 3, np.arange(8.0), np.ones((4, 12)), x, Setpoint((1.0, 2.0, 3.0), 0.5), "m"
        ),
        outputs.ForecastError(5, (0.5, 1.0), np.ones((2, 4)), None, np.zeros((2, 4)), None, True),
    ]
    for item in items:
        back = pickle.loads(pickle.dumps(item))
        assert type(back) is type(item) and _values(back) == _values(item)


def test_every_record_class_is_pickled_by_its_fields():
    classes = [
        c
        for c in vars(messages).values()
        if isinstance(c, type) and dataclasses.is_dataclass(c) and c.__module__ == messages.__name__
    ]
    assert len(classes) >= 12
    for cls in [*classes, outputs.Estimate, outputs.Forecast, outputs.ForecastError]:
        assert "__reduce__" in vars(cls), cls.__name__
