"""The estimators of the joint angles from an arm cloud: the graph fit and its learned
correction, the paper's own graph method, the sparse 3D CNN, the Kalman smoother, and how
several estimates of one moment are combined."""
