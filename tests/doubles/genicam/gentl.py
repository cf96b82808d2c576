"""``genicam.gentl`` double: the exception classes (same names and hierarchy as genicam 1.6) and enums."""

from enum import IntEnum


class GenericException(Exception):
    pass


def _exc(name: str) -> type:
    return type(name, (GenericException,), {"__module__": __name__})


ErrorException = _exc("ErrorException")
NotInitializedException = _exc("NotInitializedException")
NotImplementedException = _exc("NotImplementedException")
ResourceInUseException = _exc("ResourceInUseException")
AccessDeniedException = _exc("AccessDeniedException")
InvalidHandleException = _exc("InvalidHandleException")
InvalidIdException = _exc("InvalidIdException")
NoDataException = _exc("NoDataException")
InvalidParameterException = _exc("InvalidParameterException")
IoException = _exc("IoException")
TimeoutException = _exc("TimeoutException")
AbortException = _exc("AbortException")
InvalidBufferException = _exc("InvalidBufferException")
NotAvailableException = _exc("NotAvailableException")
InvalidAddressException = _exc("InvalidAddressException")
BufferTooSmallException = _exc("BufferTooSmallException")
InvalidIndexException = _exc("InvalidIndexException")
ParsingChunkDataException = _exc("ParsingChunkDataException")
InvalidValueException = _exc("InvalidValueException")
ResourceExhaustedException = _exc("ResourceExhaustedException")
OutOfMemoryException = _exc("OutOfMemoryException")
BusyException = _exc("BusyException")
LoadLibraryException = _exc("LoadLibraryException")
ClosedException = _exc("ClosedException")


class PAYLOADTYPE_INFO_IDS(IntEnum):
    PAYLOAD_TYPE_UNKNOWN = 0
    PAYLOAD_TYPE_IMAGE = 1
    PAYLOAD_TYPE_RAW_DATA = 2
    PAYLOAD_TYPE_FILE = 3
    PAYLOAD_TYPE_CHUNK_DATA = 4
    PAYLOAD_TYPE_JPEG = 5
    PAYLOAD_TYPE_JPEG2000 = 6
    PAYLOAD_TYPE_H264 = 7
    PAYLOAD_TYPE_CHUNK_ONLY = 8
    PAYLOAD_TYPE_DEVICE_SPECIFIC = 9
    PAYLOAD_TYPE_MULTI_PART = 10


class DEVICE_ACCESS_FLAGS_LIST(IntEnum):
    DEVICE_ACCESS_UNKNOWN = 0
    DEVICE_ACCESS_NONE = 1
    DEVICE_ACCESS_READONLY = 2
    DEVICE_ACCESS_CONTROL = 3
    DEVICE_ACCESS_EXCLUSIVE = 4
