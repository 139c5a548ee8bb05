"""What a plant side sends each step and how the controller side assembles ξ from it (paper eq. (8)).

Shared by both roles; it holds names and index orders only.
"""

from __future__ import annotations

import numpy as np

#: What a plant side sends each step: its own controller state and signals, in this order.
OWN_NAMES = ("e", "e_dot", "q", "z", "i_prev", "theta", "omega", "tau_ext", "friction")
OWN_THETA, OWN_TAU_EXT = 5, 7
#: ξ = [own (9), other's θ, other's τ̂e][XI_ORDER]: [x; θ_other, θ_self, ω_self, τ̂e_other, τ̂e_self, f_self].
XI_ORDER = np.array([0, 1, 2, 3, 4, 9, 5, 6, 10, 7, 8])
assert [(OWN_NAMES + ("theta_other", "tau_ext_other"))[i] for i in XI_ORDER][5:] == [
    "theta_other", "theta", "omega", "tau_ext_other", "tau_ext", "friction"]
#: The entries of the own signals that the other arm's controller side receives (and the archive stores).
SHARED = np.array([OWN_THETA, OWN_TAU_EXT])
#: Each entry of ξ (XI_ORDER of [own; other's θ, τ̂e]) as an index into [own; other], both whole: ξ in one gather
XI_OF_BOTH = np.array([i if i < len(OWN_NAMES) else len(OWN_NAMES) + int(SHARED[i - len(OWN_NAMES)])
                       for i in XI_ORDER])

#: A retimed archive (memory.retime) gives each step two terms per signal, [θa, τ̂a, θb, τ̂b]: the second pair
#: sits after the first in [own; other] and is met by Φ's θ_other and τ̂e_other columns a second time, as two
#: extra columns of ξ (11 and 12). GATHER maps every column of ξ, those two included, into [own; other].
THETA_OTHER_B, TAU_EXT_OTHER_B = 11, 12
GATHER = np.r_[XI_ORDER, 11, 12]


#: The lattice scheme's packing (roles/lattice_plant.py, roles/lattice_controller.py): one ciphertext holds every
#: joint's ξ of both arms, each row of Φ in a block of LATTICE_ROW_SLOTS slots (ξ's 11 columns, padded), rows of
#: the leader then of the follower, joint after joint; Φ is packed the same way, so that one slot-by-slot product
#: holds every Φ_rc ξ_c, and each block's sum is one ψ_r.
LATTICE_ROW_SLOTS = 16


def lattice_row_blocks(joints: int, rows: int, arms: int = 2) -> np.ndarray:
    """The first slot of each (joint, arm, row) block: shape (joints, arms, rows) (a replay's loop has one arm)."""
    return (np.arange(joints * arms * rows).reshape(joints, arms, rows) * LATTICE_ROW_SLOTS).astype(np.int64)
