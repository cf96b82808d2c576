"""Test double of Photoneo's ``phoxi_api`` 1.1 (Python wrapper of the PhoXi Control C API).

Same module paths, class names, signatures and exceptions as the parts woundscan uses:
``PhoXiControl(api_lib_path)`` (finds the library through ``$PHOXI_CONTROL_PATH``),
``is_phoxicontrol_running``, ``get_device_list``, ``connect(device_id, address, timeout_ms)``,
``PhoXiDevice`` (``TriggerMode``, ``set_frame_settings``, ``start/stop_acquisition``,
``trigger_frame``, ``get_frame``, ``disconnect``) and ``PhoXiFrame``. Behind it sits
``phoxi_api._fake`` (not part of the real package): the simulated PhoXi Control application and
its units, which replay PhoXi native frames and inject failures. Never ship it.
"""

from ._phoxi_device import PhoXiDevice as PhoXiDevice
from ._phoxi_frame import PhoXiFrame as PhoXiFrame
from .api import PhoXiControl as PhoXiControl
from .exceptions import PhoXiError as PhoXiError, PhoXiTimeoutError as PhoXiTimeoutError
