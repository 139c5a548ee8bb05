"""The simulated system: the controller design Φ, the arms' physics, the operator and the environment, the
declared bounds and the paper's scenarios. No cryptography here."""
