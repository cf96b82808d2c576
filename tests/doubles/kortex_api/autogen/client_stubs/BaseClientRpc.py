from kortex_api.RouterClient import RouterClientSendOptions


class BaseClient:
    def __init__(self, router) -> None:
        self.router = router

    def _dev(self, options):
        return self.router._device().call(self.router.transport, options)

    def GetArmState(self, deviceId=0, options=RouterClientSendOptions()):
        return self._dev(options).get_arm_state()

    def GetActuatorCount(self, deviceId=0, options=RouterClientSendOptions()):
        return self._dev(options).get_actuator_count()

    def SetServoingMode(self, servoingmodeinformation, deviceId=0, options=RouterClientSendOptions()):
        return self._dev(options).set_servoing_mode(servoingmodeinformation)

    def GetServoingMode(self, deviceId=0, options=RouterClientSendOptions()):
        return self._dev(options).get_servoing_mode()

    def ValidateWaypointList(self, waypointlist, deviceId=0, options=RouterClientSendOptions()):
        return self._dev(options).validate_waypoint_list(waypointlist)

    def GetTrajectoryErrorReport(self, deviceId=0, options=RouterClientSendOptions()):
        return self._dev(options).get_trajectory_error_report()

    def ExecuteWaypointTrajectory(self, waypointlist, deviceId=0, options=RouterClientSendOptions()):
        return self._dev(options).execute_waypoint_trajectory(waypointlist)

    def OnNotificationActionTopic(self, callback, notificationoptions, deviceId=0,
                                  options=RouterClientSendOptions()):
        return self._dev(options).subscribe_actions(callback, notificationoptions)

    def Unsubscribe(self, notificationhandle, deviceId=0, options=RouterClientSendOptions()):
        return self._dev(options).unsubscribe(notificationhandle)

    def Stop(self, deviceId=0, options=RouterClientSendOptions()):
        return self._dev(options).stop()

    def ApplyEmergencyStop(self, deviceId=0, options=RouterClientSendOptions()):
        return self._dev(options).apply_emergency_stop()

    def ClearFaults(self, deviceId=0, options=RouterClientSendOptions()):
        return self._dev(options).clear_faults()
