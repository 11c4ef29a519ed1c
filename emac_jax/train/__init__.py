"""Training of EMAC+ (pure, jittable): the VLM's DPO step (`dpo`), the aggregated dataset D (`buffer`)."""
