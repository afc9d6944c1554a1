"""Motion in: AMASS .npz and BVH readers, retargeted to the 24 SMPL joints."""
