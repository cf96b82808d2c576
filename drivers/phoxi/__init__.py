"""Photoneo PhoXi M 3D scanner: device-native frame type and its conversion to ``ScanFrame``
(``convert``), and the two real ``Scanner`` backends behind one config/factory (``config``):
GigE Vision via harvesters (``gige``) and PhoXi Control via phoxi-api (``phoxi_control``).
Vendor packages are imported on connect only, so this package imports without them.
"""
