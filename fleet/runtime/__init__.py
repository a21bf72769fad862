"""The runtime: the in-process driver (``fleet sim``), the supervisor, the router, and the tap.
"""
