"""3GPP TR 36.777 UMi-AV radio link model (numpy only)."""
