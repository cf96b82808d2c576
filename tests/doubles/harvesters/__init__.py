"""Test double of ``harvesters`` 1.4 (GenICam consumer) with a simulated PhoXi M behind a fake producer.

``harvesters.core`` has the same class names, call signatures and behaviour as the parts of the real
package woundscan uses (``Harvester.add_file/update/device_info_list/create/reset``,
``ImageAcquirer.remote_device.node_map/start/stop/fetch/destroy``, ``Buffer.payload.components``
and ``queue()``), and raises the same exceptions (``genicam.gentl.TimeoutException`` from a fetch
that times out, ``ValueError`` when ``create`` finds no device, …). ``harvesters._fake`` is not part
of the real package: it holds the simulated devices the tests script. Put ``tests/doubles`` on
``sys.path`` (the tests' fixture does, and removes it again) to use it; never ship it.
"""
