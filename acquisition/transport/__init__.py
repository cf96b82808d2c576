"""Transport and site security: the Zenoh bus (``bus``), the telemetry schemas (``schemas``), the
site router and its ACL (``router``), the site PKI (``pki``), the remote monitor (``monitor``) and
its Foxglove bridge."""
