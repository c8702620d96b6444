"""Experiment profiles shipped with hilctl (installed as the package hilctl.profiles)."""
