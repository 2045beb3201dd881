"""Model hub: shareable adapter artifacts, official-checkpoint import."""
