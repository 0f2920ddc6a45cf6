"""PCA subspace and GNS-style graph neural network of the reduced granular dynamics.

Training, evaluation, baselines, the differentiable stacked-state transition and the model
node. Public entry points: ``gran_model.model_io.load_model(dir) -> LearnedModel``,
``gran_model.pca.fit_pca``, ``gran_model.training.train``.
"""
