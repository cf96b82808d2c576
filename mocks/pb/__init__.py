"""Generated gRPC/protobuf modules for ``mocks/sim_truth.proto`` (see ``woundscan.drivers.kinova.gen_proto``):
``from woundscan.mocks.pb import sim_truth_pb2, sim_truth_pb2_grpc``."""
