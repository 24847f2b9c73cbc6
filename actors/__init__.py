"""Actors: sample episodes under the current policy and the baseline policy."""
