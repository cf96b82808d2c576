"""Gen3 vision module (RTSP colour + 16-bit depth) and USB RealSense (pyrealsense2)."""
