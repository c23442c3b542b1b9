"""pyserial URL handlers of the driver (pyserial imports ``<package>.protocol_<scheme>``).

:mod:`.protocol_emulator` serves ``emulator://``; :mod:`idcmm.driver.transport`
adds this package to ``serial.protocol_handler_packages``.
"""
