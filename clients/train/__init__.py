"""Training the learned segmenter (``aras train segmenter``): simulated and user data, the loop, its evaluation."""
