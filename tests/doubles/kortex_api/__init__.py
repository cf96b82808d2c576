"""Test double of Kinova's ``kortex_api`` 2.6 Python package (the vendor wheel is not on PyPI).

Same module paths, class names, call signatures, message field names, enum values and exception
codes as the parts of the real API that ``woundscan.drivers.kinova.kortex_backend`` uses; message classes are
plain Python objects instead of protobuf. Behind the transport sits ``kortex_api._device.FakeGen3``,
a small controller model the tests script (rejections, aborts, silence, faults). Put
``tests/doubles`` on ``sys.path`` to use it; never ship it.
"""
