"""MJCF names of the Co-Exos scene, in one place.

Every joint, body and site the code touches is named here; nothing else in the
package spells an MJCF name.  Order matters: tuples below fix the order of the
per-joint arrays in parameter sets, trial files and the controller.
"""

# Active joints (paper §2.2, Table 3).
R1, R2, R3, R4, R5 = "R1", "R2", "R3", "R4", "R5"
ACTIVE_JOINTS = (R1, R2, R3, R4, R5)

# Passive sliders: P1/P2 at the base (x, y of the GH), P3 along the upper arm
# inside R3's ring, P4 along the forearm inside R5's ring.
P1, P2, P3, P4 = "P1", "P2", "P3", "P4"
SLIDERS = (P1, P2, P3, P4)

# Passive rotations between P3 / P4 and the cuffs (the paper calls them R1 and
# R2 with an underline; we name them by the segment they hold).
R_UA, R_FA = "R_ua", "R_fa"
PASSIVE_ROTATIONS = (R_UA, R_FA)

PASSIVE_JOINTS = SLIDERS + PASSIVE_ROTATIONS
EXO_JOINTS = (P1, P2, R1, R2, R3, P3, R_UA, R4, R5, P4, R_FA)

# Human arm (right arm; the left is built by mirroring).
GH_X, GH_Y, GH_Z = "gh_x", "gh_y", "gh_z"
GH_JOINTS = (GH_X, GH_Y, GH_Z)
SHOULDER = "shoulder"          # ball joint (quaternion in qpos)
ELBOW, PRONATION = "elbow", "pronation"
ARM_JOINTS = GH_JOINTS + (SHOULDER, ELBOW, PRONATION)

# Bodies whose properties depend on the participant.
SCAPULA, HUMERUS, FOREARM, HAND = "scapula", "humerus", "forearm", "hand"
P1_CARRIAGE = "p1_carriage"   # exo base: placed d0 above the GH
R4_LINK = "r4_link"           # exo elbow: placed at d0 + upper-arm length
P3_CARRIAGE, P4_CARRIAGE = "p3_carriage", "p4_carriage"
UA_CUFF, FA_CUFF = "ua_cuff", "fa_cuff"

# Cuffs: (exo site, arm site) pairs joined by the tissue model.
UA_CUFF_SITE, UA_STRAP_SITE = "ua_cuff_exo", "ua_strap"
FA_CUFF_SITE, FA_STRAP_SITE = "fa_cuff_exo", "fa_strap"
CUFFS = ("upper_arm", "forearm")
CUFF_SITES = ((UA_CUFF_SITE, UA_STRAP_SITE), (FA_CUFF_SITE, FA_STRAP_SITE))

# The two arms the model mirrors, and the two anthropometric tables (de Leva 1996).
SIDES = ("right", "left")
SEXES = ("male", "female")
