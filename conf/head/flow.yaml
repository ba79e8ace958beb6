# @package _global_
# head=flow: the GR00T-style flow-matching action head.
head: flow
