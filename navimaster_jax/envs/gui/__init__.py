"""envs/gui"""
