"""The loops that run the roles together: saving (record), loading (replay), the real-time clock, traces and
metrics. They run the plant side, so they hold the secret key they are given."""
