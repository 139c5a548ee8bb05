"""The paper's two roles in the encrypted loop (fig. 2): the plant side (roles.plant, the only holder of the secret
key) and the controller side (roles.controller, no key of any kind); roles.layout is what passes between them."""
