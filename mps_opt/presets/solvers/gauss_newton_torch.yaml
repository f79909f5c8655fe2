# gauss_newton on torch tensors (pip install mps-opt[torch]).
name: gauss_newton_torch
dtype: float32
device: cpu
threads: 1          # torch.set_num_threads (process-wide); 0 leaves torch's choice
max_iterations: 10
tol: 1.0e-4
damping: 0.0
