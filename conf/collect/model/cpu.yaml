# @package _global_
# model=cpu (the default): the values of conf/collect.yaml as they are (64x64 views).
