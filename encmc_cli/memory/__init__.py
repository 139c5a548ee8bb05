"""The secure motion memory (paper eq. (11)): archives of ciphertexts with the public key only. Nothing in this
package loads or reads a secret key (tests/roles/test_roles.py); the format is specified in archives/README.md."""
