from kortex_api.autogen.messages._msg import Message

_BASE = ("active_state_connection_identifier active_state arm_voltage arm_current temperature_cpu "
         "temperature_ambient imu_acceleration_x imu_acceleration_y imu_acceleration_z imu_angular_velocity_x "
         "imu_angular_velocity_y imu_angular_velocity_z tool_pose_x tool_pose_y tool_pose_z tool_pose_theta_x "
         "tool_pose_theta_y tool_pose_theta_z tool_twist_linear_x tool_twist_linear_y tool_twist_linear_z "
         "tool_twist_angular_x tool_twist_angular_y tool_twist_angular_z tool_external_wrench_force_x "
         "tool_external_wrench_force_y tool_external_wrench_force_z tool_external_wrench_torque_x "
         "tool_external_wrench_torque_y tool_external_wrench_torque_z fault_bank_a fault_bank_b warning_bank_a "
         "warning_bank_b commanded_tool_pose_x commanded_tool_pose_y commanded_tool_pose_z "
         "commanded_tool_pose_theta_x commanded_tool_pose_theta_y commanded_tool_pose_theta_z").split()
_INT = {"active_state_connection_identifier", "active_state", "fault_bank_a", "fault_bank_b", "warning_bank_a",
        "warning_bank_b"}


class BaseFeedback(Message):
    _fields = {k: (0 if k in _INT else 0.0) for k in _BASE}


class ActuatorFeedback(Message):
    _fields = {"command_id": 0, "status_flags": 0, "jitter_comm": 0, "position": 0.0, "velocity": 0.0,
               "torque": 0.0, "current_motor": 0.0, "voltage": 0.0, "temperature_motor": 0.0,
               "temperature_core": 0.0, "fault_bank_a": 0, "fault_bank_b": 0, "warning_bank_a": 0,
               "warning_bank_b": 0}


class Feedback(Message):
    _fields = {"frame_id": 0, "base": BaseFeedback, "actuators": [ActuatorFeedback]}
