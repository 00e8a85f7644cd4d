"""miucb's world side: the ground truth, the world server and what they share with the agents
(the kernel). A seed is the same mission on every CPU and whatever a process imported first:
every float a plan depends on is computed by `kernel/numerics.py`, never by a numpy or BLAS
kernel chosen by CPU (docs/architecture.md, "Numerics")."""
