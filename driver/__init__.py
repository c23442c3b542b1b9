"""idcmm.driver: the Immersion HCI protocol, the arm session and the emulator."""
