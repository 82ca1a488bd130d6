"""The MuJoCo simulation: model, step kernel, faults, twin, batches, comparisons."""
