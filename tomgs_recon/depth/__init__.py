"""tomgs_recon.depth"""
