from kortex_api.autogen.messages._msg import Message


class CreateSessionInfo(Message):
    _fields = {"username": "", "password": "", "session_inactivity_timeout": 0,
               "connection_inactivity_timeout": 0}


class SessionHandle(Message):
    _fields = {"identifier": 0, "user_handle": 0}
