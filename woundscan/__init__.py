"""woundscan: drivers and acquisition daemon of a robot-driven chronic-wound 3D scanner."""
