"""tomgs_recon.simulate"""
