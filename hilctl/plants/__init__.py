"""Plants: the simulated arm (and, later, the arm on a CAN bus)."""
