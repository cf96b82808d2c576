"""``PhoXiFrame`` double: the attributes of phoxi-api 1.1's frame (``Successful``, ``Info``, matrices)."""


class PhoXiFrame:
    def __init__(self, info: dict, mats: dict, additional_components: dict | None = None):
        self.Info = info.get("info")
        self.Successful = info.get("successful")
        self.Messages = info.get("msgs")
        self.PointCloud = mats.get("point_cloud")
        self.NormalMap = mats.get("normal_map")
        self.DepthMap = mats.get("depth_map")
        self.ConfidenceMap = mats.get("confidence_map")
        self.EventMap = mats.get("event_map")
        self.Texture = mats.get("texture")
        self.ColorCameraImage = mats.get("color_camera_image")
        self.CustomMessage = info.get("custom_message")
        self.AdditionalComponents = additional_components or {}

    def __repr__(self):
        return repr({k: (getattr(v, "shape", v)) for k, v in self.__dict__.items()})
