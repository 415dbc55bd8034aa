"""envs/embodied"""
