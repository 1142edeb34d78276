# Global identifier of a DDS entity (jazzy and later: 16 bytes).
uint8[16] data
