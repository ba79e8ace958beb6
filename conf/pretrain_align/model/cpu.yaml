# @package _global_
# model=cpu (the default): the values of conf/pretrain.yaml / conf/align.yaml as they are (the CPU scale is the
# embedded default: the tiny cpu preset, a few hundred steps).
