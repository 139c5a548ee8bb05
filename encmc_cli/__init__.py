"""encmc: encrypted motion-copying (Takanashi, Teranishi, Kogiso, "Secure Motion-Copying via Homomorphic
Encryption")."""

__version__ = "0.1.0"
