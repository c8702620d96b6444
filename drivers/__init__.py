"""CAN drivers shipped with hilctl (import name hilctl_drivers), discovered through the entry-point
group `hilctl.drivers`. The MIT-mode and CiA 402 drivers arrive with the CAN path."""
