"""LIFT-GS losses (paper section 3.2, appendix A.1; docs/DESIGN.md "Training"): Hungarian matching on
sampled pixels, mask BCE + dice, soft-token cross-entropy with a no-match token, L1 + SSIM on RGB, feature
InfoNCE."""
