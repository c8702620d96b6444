"""hilctl: EKF-ESO + NFTSMC trajectory-tracking experiments on a six-axis arm, simulated or on CAN."""

__version__ = "0.1.0"
