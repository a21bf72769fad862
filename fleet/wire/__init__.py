"""The wire: every message and its codec, every Zenoh key, the bus, Zenoh configs and user errors.

The bottom layer of ``fleet``: it imports nothing of the project but the pure core.
"""
