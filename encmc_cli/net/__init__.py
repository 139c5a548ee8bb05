"""The networked configuration (paper sec. 3, fig. 5): the controller side and the memory as services.

- :mod:`protocol`: the messages and their validation (specified in PROTOCOL.md beside this file).
- :mod:`transport`: ZeroMQ sockets with CURVE authentication and encryption, and the transport key files.
- :mod:`controller_service` and :mod:`controller_client`: the controller side remote from the plant side.
- :mod:`memory_service` and :mod:`memory_client`: the secure motion memory on a server.
"""
