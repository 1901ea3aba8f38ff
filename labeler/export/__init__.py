"""`liftgs-export`: bundles the labeler accepts, made from checkpoints on disk (no download): Hugging Face
`SamModel` / `Sam2Model` / `CLIPModel` / `SiglipModel` folders through `transformers`, segment-anything
`.pth` files through `segment_anything`. Every export ends with a parity check (ONNX against torch on a
test image). Needs the `[export]` extra; nothing else imports this package."""
