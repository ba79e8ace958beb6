# @package _global_
# model=cpu (the default): the values of conf/pipeline.yaml as they are (every stage at the CPU scale).
