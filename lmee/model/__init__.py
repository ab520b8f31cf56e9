"""The LMEE model and its solvers: parameters, the paper's equations (1)-(12), the exact
(reduced) and Nelder-Mead solvers, the protocol's simulation, and the Appendix's
virtual-spring integral."""
