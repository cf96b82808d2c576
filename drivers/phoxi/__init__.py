"""Photoneo PhoXi M 3D scanner: device-native frame type and its conversion to ``ScanFrame``."""
