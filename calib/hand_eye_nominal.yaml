# Nominal T_hand_camera (camera optical frame in the JACO2 hand frame, DH frame 6), the
# seed paper's T67 made proper. The paper prints rotation diag(-1, -1, -1), which has
# determinant -1 (a reflection, not a rotation); diag(-1, -1, 1), 180 deg about z, with the
# same translation is the nearest proper reading (../shared/FACTS.md).
# Source: Ogawa et al., SHS Web of Conf. 102, 04010 (2021). Metres.
translation: [0.0, 0.055, -0.065]
rotation: [[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]
