# @package _global_
# The published settings, unchanged.
