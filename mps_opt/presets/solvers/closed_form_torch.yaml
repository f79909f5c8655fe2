# closed_form on torch tensors (pip install mps-opt[torch]).
name: closed_form_torch
dtype: float32
device: cpu
threads: 1          # torch.set_num_threads (process-wide); 0 leaves torch's choice
