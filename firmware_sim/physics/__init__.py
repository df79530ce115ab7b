"""Suspension physics: parameters, network builder, frequency and time domain, roads."""
