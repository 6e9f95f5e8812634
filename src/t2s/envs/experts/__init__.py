"""Scripted experts: privileged-state controllers that emit the 7-d OSC actions a policy emits."""
