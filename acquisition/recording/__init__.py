"""Recording and handoff: the MCAP recorder (``recorder``, its writer child process), the handoff
bundle (``bundle``) and the scan's at-a-glance report (``report``)."""
