# @package _global_
# recon_frame=last: the visual stream reconstructs the window's last frame (the paper's Table 13).
recon_frame: last
