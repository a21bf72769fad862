"""Recording runs to MCAP and studying them: record, info, replay, verify, resim, recover."""
