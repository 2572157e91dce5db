"""The gateway's OPC-UA flag server, by concern.

- :mod:`gateway.opcua.server`: :class:`~gateway.opcua.server.FlagServer`, the address
  space (``CDPR/<robot>/Detector``) and what it publishes;
- :mod:`gateway.opcua.process`: the server run in a child process of its own, so no
  client can delay the gateway's ADS writes;
- :mod:`gateway.opcua.security`: logins, roles and what each session may see and do;
- :mod:`gateway.opcua.pki`: the server's key pair and the client trust store;
- :mod:`gateway.opcua.passwords`: the salted PBKDF2 hashes the config stores;
- :mod:`gateway.opcua.limits`: what one session and one request may cost (operation
  limits, publishing interval floor, subscription and monitored item caps) and the
  refusal of security policies the server does not offer;
- :mod:`gateway.opcua.logins`: back-off and lock-out of failed logins.

Importing this package (or :mod:`~gateway.opcua.passwords`) loads no asyncua.
"""
