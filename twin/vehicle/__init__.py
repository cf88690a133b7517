"""The vehicle: presets, rigid-body dynamics, controllers (LQR), the closed loop and integrators."""
