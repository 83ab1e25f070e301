"""tomgs_recon.enhance"""
