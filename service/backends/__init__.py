"""Model backends: reasoners (the VLM stage), segmenters and depth estimators, one interface each."""
