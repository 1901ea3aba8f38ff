"""liftgs: posed RGB-D scans to a 3D vision-language grounding model without 3D annotation (LIFT-GS).

Every part installs under this one namespace: `liftgs.schemas` (the data contracts), `liftgs.labeler`,
`liftgs.trainer`, `liftgs.inference`, `liftgs.evaluation`, `liftgs.viewer`, `liftgs.pipelines`."""
