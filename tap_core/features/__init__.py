"""Sparse dictionaries of what a policy's layers represent (issue 44): TopK SAEs on phi's
spatial and pooled maps, the keypoints and f_theta's readout, measured by reconstruction and
by the action with the reconstruction spliced in, described by their correlations with the
simulator's state and their generality, and steered or ablated in closed loop."""
