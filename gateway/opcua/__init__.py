"""Parts of the gateway's OPC-UA flag server (``gateway.opcua_server``).

- :mod:`gateway.opcua.limits`: what one session and one request may cost (operation
  limits, publishing interval floor, subscription and monitored item caps) and the
  refusal of security policies the server does not offer;
- :mod:`gateway.opcua.logins`: back-off and lock-out of failed logins.
"""
