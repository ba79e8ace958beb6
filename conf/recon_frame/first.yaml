# @package _global_
# recon_frame=first: the visual stream reconstructs the window's first frame (the paper's Table 13).
recon_frame: first
