"""MCAP through the mcap package: MAVLink-in-MCAP, the twin's channels, viewer schemas, reading
back."""
