"""Kinova Gen3 7-DoF: gRPC arm service (arm.proto), asyncio client, Kortex bridge, kinematic model, motion."""
