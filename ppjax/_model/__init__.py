"""The model and its math: the ball's coefficients and the filter's settings (with their ranges and
their file), the flight and the rebound, Part A's filter, the spin's least squares, Part B's hitting point and
its fusion. Pure functions of arrays; nothing here runs a batch or reads a file of captures."""
