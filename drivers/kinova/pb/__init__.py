"""Generated gRPC/protobuf modules for ``arm.proto`` (see ``woundscan.drivers.kinova.gen_proto``).

Import the messages as ``from woundscan.drivers.kinova.pb import arm_pb2, arm_pb2_grpc``. Under a protobuf 3.x
runtime (the Kortex bridge environment) the modules generated there by ``gen_proto --legacy`` are
used instead, because code from a current protoc does not load on the old runtime.
"""

from google.protobuf import __version__ as _protobuf_version

if int(_protobuf_version.split(".")[0]) < 4:
    try:
        from woundscan.drivers.kinova.pb_legacy import arm_pb2, arm_pb2_grpc  # noqa: F401
    except ImportError as e:  # pragma: no cover - only in the bridge environment
        raise ImportError(
            f"protobuf {_protobuf_version} cannot load the committed arm.proto code; run "
            "`python -m woundscan.drivers.kinova.gen_proto --legacy` in this environment first (drivers/kinova/README.md)"
        ) from e
else:
    from woundscan.drivers.kinova.pb import arm_pb2, arm_pb2_grpc  # noqa: F401
