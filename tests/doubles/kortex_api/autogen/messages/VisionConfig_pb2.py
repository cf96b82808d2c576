from kortex_api.autogen.messages._msg import Enum, Message, export

Sensor = export(globals(), Enum("Sensor", {"SENSOR_UNSPECIFIED": 0, "SENSOR_COLOR": 1, "SENSOR_DEPTH": 2}))
Resolution = export(globals(), Enum("Resolution", {
    "RESOLUTION_UNSPECIFIED": 0, "RESOLUTION_320x240": 1, "RESOLUTION_424x240": 2, "RESOLUTION_480x270": 3,
    "RESOLUTION_640x480": 4, "RESOLUTION_1280x720": 5, "RESOLUTION_1920x1080": 6}))


class SensorIdentifier(Message):
    _fields = {"sensor": 0}


class DistortionCoefficients(Message):
    _fields = {"k1": 0.0, "k2": 0.0, "k3": 0.0, "p1": 0.0, "p2": 0.0}


class IntrinsicParameters(Message):
    _fields = {"sensor": 0, "resolution": 0, "principal_point_x": 0.0, "principal_point_y": 0.0,
               "focal_length_x": 0.0, "focal_length_y": 0.0, "distortion_coeffs": DistortionCoefficients}


class RotationMatrixRow(Message):
    _fields = {"column1": 0.0, "column2": 0.0, "column3": 0.0}


class RotationMatrix(Message):
    _fields = {"row1": RotationMatrixRow, "row2": RotationMatrixRow, "row3": RotationMatrixRow}


class TranslationVector(Message):
    _fields = {"t_x": 0.0, "t_y": 0.0, "t_z": 0.0}


class ExtrinsicParameters(Message):
    _fields = {"rotation": RotationMatrix, "translation": TranslationVector}
