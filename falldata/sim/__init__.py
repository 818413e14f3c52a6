"""Stage 1, simulate: the G1 walking under failure factors, recorded step by step.

`robot` (the instrumented MJCF), `factors/` (one module per failure factor, plus the
co-occurrence table), `config` (typed generation settings), `episode` (sampling an
episode's spec from (seed, index)), `columns` (what a step records), `falls` (contact
events and fall confirmation), `simulator` (the batched lockstep loop), `pd` (the PD
command and gain scales), `restore` (rebuild a recorded step), `executors` (workers).
"""
