"""Column names of the exported tables: units in the names, one place for all of them.

The state's 12 components keep their order (``twin.state.STATE_NAMES``) with a unit suffix:
``x_m``, ``vx_mps``, ``roll_rad``, ``p_radps``. Position and velocity are in the vehicle's local
NED frame, angles ZYX Euler, rates FRD body rates. ``docs/export.md`` documents every column and
a test holds it to these lists.
"""

from __future__ import annotations

from twin.state import STATE_NAMES, STATE_UNITS

#: unit -> the suffix a column name carries
UNIT_SUFFIX: dict[str, str] = {"m": "m", "m/s": "mps", "rad": "rad", "rad/s": "radps"}
#: the state's columns: x_m, y_m, z_m, vx_mps, vy_mps, vz_mps, roll_rad, ..., r_radps
STATE_COLUMNS: tuple[str, ...] = tuple(
    f"{n}_{UNIT_SUFFIX[u]}" for n, u in zip(STATE_NAMES, STATE_UNITS, strict=True)
)
POSITION_COLUMNS: tuple[str, ...] = STATE_COLUMNS[0:3]
#: an error group's unit suffix (the Euclidean norm of the group's components)
GROUP_UNITS: dict[str, str] = {"position": "m", "velocity": "mps", "attitude": "rad"}
GROUP_UNITS["rates"] = "radps"
#: the error blocks of ``/twin/forecast/error``, in message order
ERROR_BLOCKS: tuple[str, ...] = ("vs_estimate", "vs_truth", "cv_vs_estimate", "cv_vs_truth")


def prefixed(prefix: str, names: tuple[str, ...] = STATE_COLUMNS) -> list[str]:
    """``names`` with ``prefix`` before each (``pred_`` -> ``pred_x_m``, ...)."""
    return [prefix + n for n in names]


ESTIMATE_HEAD = ["sysid", "log_time_ns", "t_ns", "t_s"]
ESTIMATE_TAIL = ["nis", "nis_dim", "measurement", "accepted", "reinitialised"]
ESTIMATE_COLUMNS: list[str] = [
    *ESTIMATE_HEAD, *STATE_COLUMNS, *prefixed("sigma_"), *ESTIMATE_TAIL
]  # fmt: skip

SETPOINT_COLUMNS = ["setpoint_x_m", "setpoint_y_m", "setpoint_z_m", "setpoint_yaw_rad"]
FORECAST_HEAD = ["sysid", "forecast_id", "log_time_ns", "t0_ns", "t0_s", "tau_s", "t_s"]
FORECAST_HEAD += ["method", "model_id"]
FORECAST_COLUMNS: list[str] = [
    *FORECAST_HEAD,
    *SETPOINT_COLUMNS,
    *prefixed("pred_"),
    *prefixed("real_"),
    *prefixed("cv_", POSITION_COLUMNS),
    *prefixed("hold_", POSITION_COLUMNS),
]

ERROR_HEAD = ["sysid", "log_time_ns", "t0_ns", "t0_s", "setpoint_changed", "setpoint_stale"]
STATS_HEAD = ["topic", "log_time_ns", "log_time_s"]


def horizon_suffix(key: str) -> str:
    """A horizon key of the error messages as a column suffix: ``t0_5`` -> ``tau0_5s``."""
    return f"tau{key[1:]}s" if key.startswith("t") else key


def error_column(block: str, group: str, key: str) -> str:
    """``vs_truth``, ``position``, ``t2_5`` -> ``vs_truth_position_m_tau2_5s``."""
    return f"{block}_{group}_{GROUP_UNITS[group]}_{horizon_suffix(key)}"


def error_columns(horizon_keys: list[str]) -> list[str]:
    """Every error column for these horizon keys (``t0_5`` ...), block-major, in message order."""
    return [error_column(b, g, k) for b in ERROR_BLOCKS for g in GROUP_UNITS for k in horizon_keys]
