# IPOPT through CasADi; NLPs built once per structure with parameters for the data.
name: ipopt
tol: 1.0e-9
max_iter: 200
max_cpu_time: 30.0
mumps_pivot_order: 5        # METIS: 1.5-3x faster than the default here
hessian_approximation: exact
warm_start: true
threads: 1
print_level: 0
graph: kernels              # factor-graph NLP: derivatives assembled per term (fast build and Hessian); mx / sx: CasADi's AD of the whole graph
jit: true                   # graph kernels: compile the kernels to C once per process (falls back to CasADi's VM without a compiler)
jit_flags: -O1
