"""tomgs_recon.tracking"""
