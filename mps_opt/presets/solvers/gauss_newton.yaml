# Batched Gauss-Newton (the paper's inference), numpy.
name: gauss_newton
dtype: float32
max_iterations: 10
tol: 1.0e-4         # stop when the largest step < tol * (1 + max |z|)
damping: 0.0        # Levenberg-Marquardt lambda; 0 is plain Gauss-Newton
