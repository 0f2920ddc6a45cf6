"""PCA subspace and GNS-style graph neural network of the reduced granular dynamics: training, evaluation, model node."""
