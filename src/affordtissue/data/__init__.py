"""Data contracts: manifests and importers, targets, sampling, decoded samples, stores and caches."""
