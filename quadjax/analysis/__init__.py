"""Batches of flights: draws, statistics, sweeps, tuning, comparisons, worst cases,
sensitivities, rare-event estimators and failure probabilities."""
