"""Field-protocol devices (BACnet/IP, Modbus TCP) for the plant adapter and the twin as a device."""
