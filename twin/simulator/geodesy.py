"""Flat-earth NED <-> WGS-84 conversion; moved to the core module ``twin.geodesy`` (the estimator
uses it too). Re-exported here so the simulator's imports keep working."""

from twin.geodesy import WGS84_A_M, WGS84_E2, WGS84_F, geodetic_to_ned, ned_to_geodetic

__all__ = ["WGS84_A_M", "WGS84_E2", "WGS84_F", "geodetic_to_ned", "ned_to_geodetic"]
