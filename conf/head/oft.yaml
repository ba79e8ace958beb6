# @package _global_
# head=oft: the OFT-style regression action head.
head: oft
