"""Testbed checks and benchmarks: the phenomena and stability per terrain (`check_sim`), the
simulation's speed (`bench_sim`), bed settling (`bench_beds`), the IQL update rate
(`bench_train`) and the two demonstrators on shared beds (`demonstrators`).
"""
