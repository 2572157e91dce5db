"""Parts of the mock PLC's ADS server that TwinCAT 3 clients rely on beyond read/write.

``datatypes``: symbol and data type entries (upload, info by name) built from
the ST executor's own types; ``notifications``: device notifications and the
notification stream; ``state``: the PLC runtime's ADS state as WriteControl
sets it. The server itself is ``plc_mock.ads_server``.
"""
