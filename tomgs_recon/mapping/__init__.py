"""tomgs_recon.mapping"""
