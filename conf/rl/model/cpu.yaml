# @package _global_
# model=cpu (the default): the values of conf/rl.yaml as they are (Ray workers, one CPU env each).
