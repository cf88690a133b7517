"""Adapters: MAVLink (pymavlink) and MCAP (mcap) in and out. The only place those are imported."""
