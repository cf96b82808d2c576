"""Hardware drivers: one package per device, each a real backend behind one small interface.

`drivers` knows nothing about the layers above it (acquisition, nbv, safety) and never imports
`mocks`; simulators implement the interfaces defined here.
"""
