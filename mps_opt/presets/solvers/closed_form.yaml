# The smoothing optimum as one cached linear map, one batched numpy product.
name: closed_form
dtype: float32      # float64 for exact comparisons
recenter: true      # subtract each trajectory's current position (float32 accuracy)
