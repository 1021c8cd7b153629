"""surfpatch.daemon: the streaming encoder and receiver (ZeroMQ).

Installed as ``surfpatch.daemon``, never as a top-level ``daemon`` package, so it
cannot clash with PyPI's python-daemon (import name ``daemon``).
"""
