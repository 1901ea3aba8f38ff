"""The LIFT-GS network (paper section 3.4, appendix A.1): SpUNet encoder, Gaussian head, grounding decoder."""
