"""The sparse 3D CNN estimator (paper section 2.3): voxels, sparse layers, network, training.

``o3dtrack.estimators.cnn.voxels`` needs only numpy; the rest needs torch (the ``cnn`` extra).
"""
