# @package _global_
# model=cpu (the default): the values of conf/tokenizer.yaml as they are (fit the compact VAE on the store).
