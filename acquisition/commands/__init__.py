"""The ``woundscan`` subcommands, one module each (``register(subparsers)``); ``acquisition.cli``
collects them."""
