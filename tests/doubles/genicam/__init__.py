"""Test double of the ``genicam`` package (EMVA GenICam reference bindings, as harvesters 1.4 uses it).

Only what harvesters and woundscan touch: ``genicam.gentl`` exception classes and enums,
``genicam.genapi`` exception classes. Class names and hierarchy match genicam 1.6 (every GenTL
exception derives from ``gentl.GenericException``, every GenApi one from ``genapi.GenericException``).
"""
