# Fault injection for tests (not for real runs): solves with `inner`, then fails a
# seeded `fraction` of the batch items (mode numerical_error or nan) or of the calls
# (mode raise). The same problem fails the same way in every process.
name: faulty
inner: closed_form
inner_options: {}
fraction: 0.25
mode: numerical_error
seed: 0
