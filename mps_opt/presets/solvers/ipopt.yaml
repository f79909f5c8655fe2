# IPOPT through CasADi; NLPs built once per shape with parameters, expanded to SX.
name: ipopt
tol: 1.0e-9
max_iter: 200
max_cpu_time: 30.0
mumps_pivot_order: 5        # METIS: 1.5-3x faster than the default here
hessian_approximation: exact
warm_start: true
threads: 1
print_level: 0
graph: mx                   # factor-graph NLP: vector MX nodes (builds in ms); sx: scalar nodes (tens of s to build at 50 agents)
